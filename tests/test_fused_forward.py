"""One-kernel forward passes (arbjax.fused_forward) against the Flax networks they replace.

The kernels run in Pallas' interpreter here; their Triton lowering is checked by lowering for
CUDA on this machine.
"""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from arbjax import arbitration, ddpg, subpolicy
from arbjax import env as env_lib
from arbjax import fused_forward as ff
from arbjax import fused_update as fu

HEAD = ("Dense_0", "Dense_1", "Dense_2", "Dense_3")


@pytest.fixture(scope="module")
def policy():
    return subpolicy.load(None, env_lib.EnvConfig())


def _subpolicy_stage(policy):
    depth = len(policy.config.hidden)
    return ff.stage(policy.params, [f"Dense_{i}" for i in range(depth + 1)], ("gelu",) * depth + ("none",))


@pytest.mark.parametrize("shape", [(4, 13), (37, 13), (3, 4, 13), (13,)])
def test_subpolicy_network_in_one_kernel_matches_flax(policy, shape):
    # 37 rows: three programs of 16, the last part padding; (13,): one row.
    x = 2.0 * jax.random.normal(jax.random.key(0), shape)
    want = subpolicy.MLP(policy.config.hidden).apply(policy.params, x)
    st = _subpolicy_stage(policy)
    got = jax.jit(lambda x: ff.forward([st], x, 2, interpret=True))(x)
    chex.assert_shape(got, shape[:-1] + (2,))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ff.reference([st], x, 2), want, rtol=1e-5, atol=1e-6)


def _paper_actor(key):
    config = arbitration.default_ddpg_config(80)
    networks = arbitration.make_networks(config, 17)
    params = networks.actor.init(key)
    # Away from the initialisation (small last layers) so that every layer matters.
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.key(9), len(leaves))
    params = jax.tree.unflatten(tree, [x + 0.3 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)])
    return config, networks, params


def test_paper_actor_with_its_head_in_one_kernel_matches_flax():
    _, networks, params = _paper_actor(jax.random.key(1))
    head = ff.head_stage({"params": params["params"]["head"]}, HEAD, skip=2)
    trainable = ff.stage(params, HEAD, ("relu", "relu", "relu", "tanh"))
    s = jax.random.normal(jax.random.key(2), (5, 17))
    want = networks.actor.apply(params, s)
    assert np.ptp(np.asarray(want)) > 0.1  # the actions differ between the states
    got = ff.forward([head, trainable], s, 2, interpret=True)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # Per seed under vmap: each seed's own matrices (a grid axis more).
    seeds = [_paper_actor(jax.random.key(k))[2] for k in (3, 4, 5)]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *seeds)
    mats = jax.vmap(lambda p: (ff.head_stage({"params": p["params"]["head"]}, HEAD, 2).matrix,
                               ff.stage(p, HEAD, ("relu", "relu", "relu", "tanh")).matrix))(stacked)
    got = jax.jit(jax.vmap(lambda m, o: ff.forward([head.replace(matrix=m[0]), trainable.replace(matrix=m[1])], o, 2,
                                                   interpret=True)))(mats, s[:3])
    want = jax.vmap(networks.actor.apply)(stacked, s[:3])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("kind", ["paper", "mlp"])
def test_act_reads_the_learners_matrix(kind):
    if kind == "paper":
        config, networks, params = _paper_actor(jax.random.key(6))
        obs_size = 17
    else:
        config = ddpg.default_config().replace(actor_hidden=(32, 16), critic_hidden=(64, 64))
        obs_size = 6
        networks = ddpg.make_networks(config, obs_size, 2)
        params = networks.actor.init(jax.random.key(6))
    spec = networks.fused
    assert ff.acts_in_kernel(spec, networks.features is not None)
    critic = networks.critic.init(jax.random.key(7))
    actor_opt = networks.actor_optimizer or optax.adam(config.actor_lr)
    critic_opt = networks.critic_optimizer or optax.adam(config.critic_lr)
    ts = ddpg.TrainState(actor_params=params, critic_params=critic, target_actor_params=params,
                         target_critic_params=critic, actor_opt_state=actor_opt.init(params),
                         critic_opt_state=critic_opt.init(critic), buffer=jnp.zeros(()), key=jax.random.key(0), episode=jnp.int32(0),
                         env_steps=jnp.int32(0), num_updates=jnp.int32(0))
    packed = fu.pack(spec, ts, 2).replace(acting_head=ff.pack_head(spec, params, obs_size))
    assert (packed.acting_head is None) == (kind == "mlp")
    obs = jax.random.normal(jax.random.key(8), (obs_size,))
    want = networks.actor.apply(params, obs)
    np.testing.assert_allclose(ff.act(spec, packed, obs, 2, interpret=True), want, rtol=1e-5, atol=1e-6)
    # fused_update="packed": the same matrix through XLA's ops
    np.testing.assert_allclose(ff.act(spec, packed, obs, 2, xla_ops=True), want, rtol=1e-5, atol=1e-6)
    # The observation carried padded (the training loop's form): one block of zero-padded rows and
    # columns, and the same action from it, bit for bit in the kernel.
    padded = ff.act_input(spec, packed, obs)
    assert padded.shape[0] == ff.ROWS and padded.shape[1] >= obs_size
    np.testing.assert_array_equal(padded[0, :obs_size], obs)
    assert not np.any(padded[1:]) and not np.any(padded[0, obs_size:])
    np.testing.assert_array_equal(ff.act_padded(spec, packed, padded, 2, interpret=True),
                                  ff.act(spec, packed, obs, 2, interpret=True))
    np.testing.assert_allclose(ff.act_padded(spec, packed, padded, 2, xla_ops=True), want, rtol=1e-5, atol=1e-6)
    # Exploring (the training loop's acting): clip(mu + noise, -1, 1) from the kernel, each entry
    # on either side of a bound, bit for bit the kernel's mu plus the noise.
    mu = ff.act_padded(spec, packed, padded, 2, interpret=True)
    for noise in (jnp.array([0.05, -0.02]), jnp.array([1.5, -1.5]) - mu):
        got = ff.explore_padded(spec, packed, padded, noise, 2, interpret=True)
        np.testing.assert_array_equal(got, jnp.clip(mu + noise, -1.0, 1.0))
        np.testing.assert_allclose(ff.explore_padded(spec, packed, padded, noise, 2, xla_ops=True),
                                   jnp.clip(want + noise, -1.0, 1.0), rtol=1e-5, atol=1e-6)
    assert np.all(np.abs(got) == 1.0)  # the second noise pushed both entries past a bound
    # An action size that is no power of two: noise and output padded for Triton's blocks (here a
    # third column of the actor's padded output, which is zero).
    noise3 = jnp.array([0.05, -0.02, 0.3])
    np.testing.assert_array_equal(ff.explore_padded(spec, packed, padded, noise3, 3, interpret=True),
                                  jnp.clip(jnp.append(mu, 0.0) + noise3, -1.0, 1.0))
    with pytest.raises(ValueError, match=r"noise of shape \(3,\), expected \(2,\)"):
        ff.explore_padded(spec, packed, padded, jnp.zeros(3), 2, interpret=True)
    with pytest.raises(ValueError, match=r"carried padded is \(16, \d+\), got \(32, "):
        ff.explore_padded(spec, packed, jnp.zeros((32, padded.shape[1])), jnp.zeros(2), 2, interpret=True)


def test_acting_kernel_needs_a_head_where_features_are_cached():
    _, networks, _ = _paper_actor(jax.random.key(0))
    assert not ff.acts_in_kernel(dataclasses.replace(networks.fused, acting_head=None), True)
    assert not ff.acts_in_kernel(dataclasses.replace(networks.fused, acting=False), True)
    assert not ff.acts_in_kernel(dataclasses.replace(networks.fused, rows_per_program=None), True)
    assert ff.acts_in_kernel(dataclasses.replace(networks.fused, acting_head=None), False)


def test_training_program_acts_in_one_kernel_on_cuda():
    # The paper's networks with the fused update: the critic's and the actor's update kernels
    # and acting's one kernel (a program per seed) in the step loop.
    from probe_envs import PointMass

    env = PointMass(max_steps=8)
    config = ddpg.default_config().replace(num_episodes=2, episode_length=8, warmup_episodes=1, buffer_size=64,
                                           batch_size=16, fused_update="on")
    networks = arbitration.make_networks(config, env.observation_size)
    fns = ddpg.make_train_fns(config, env, networks=networks)
    keys = jax.random.split(jax.random.key(0), 3)
    text = jax.jit(jax.vmap(lambda k: fns.run_episodes(fns.init(k), 2, 0))).trace(keys).lower(
        lowering_platforms=("cuda",)).as_text()
    # (The step's acting: the exploring action from one kernel, noise and clip included.)
    assert text.count("mlp_explore") >= 1 and "ddpg_critic_rows" in text
    no_acting = ddpg.make_train_fns(config, env, networks=networks.replace(
        fused=dataclasses.replace(networks.fused, acting=False)))
    text = jax.jit(jax.vmap(lambda k: no_acting.run_episodes(no_acting.init(k), 2, 0))).trace(keys).lower(
        lowering_platforms=("cuda",)).as_text()
    assert "mlp_forward" not in text and "mlp_explore" not in text and "ddpg_critic_rows" in text


def test_bad_forward_inputs_are_named(policy):
    with pytest.raises(ValueError, match="swish"):
        ff.stage(policy.params, ["Dense_0"], ["swish"])
    with pytest.raises(ValueError, match="no params\\['params'\\]\\['Dense_7'\\]"):
        ff.stage(policy.params, ["Dense_7"], ["relu"])
    st = _subpolicy_stage(policy)
    with pytest.raises(ValueError, match="the input has 40 columns"):
        ff.forward([st], jnp.zeros((2, 40)), 2, interpret=True)
    with pytest.raises(ValueError, match="out_size=20"):
        ff.forward([st], jnp.zeros((2, 13)), 20, interpret=True)
    with pytest.raises(ValueError, match="a padded input is .* got \\(2, 16\\)"):
        ff.forward_padded([st], jnp.zeros((2, 16)), 2, interpret=True)
    _, networks, params = _paper_actor(jax.random.key(0))
    bad = dataclasses.replace(networks.fused, acting_head=fu.FeatureHead("head", HEAD, skip=3))
    with pytest.raises(ValueError, match="skips 3"):
        ff.pack_head(bad, params, 17)
    bad = dataclasses.replace(networks.fused, acting_head=fu.FeatureHead("trunk", HEAD, skip=2))
    with pytest.raises(ValueError, match="'trunk'"):
        ff.pack_head(bad, params, 17)
