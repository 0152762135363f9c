"""The one-kernel DDPG update (arbjax.fused_update) against XLA's (ddpg.make_update).

The kernel runs here in Pallas' interpreter (the same arithmetic on the CPU); its Triton
lowering for a GPU is checked by lowering for CUDA on this machine.
"""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from probe_envs import PointMass

from arbjax import arbitration, ddpg
from arbjax import fused_update as fu

BATCH = 32


def _train_state(networks, config, key, obs_size):
    k_actor, k_critic, k_key = jax.random.split(key, 3)
    actor_params, critic_params = networks.actor.init(k_actor), networks.critic.init(k_critic)
    actor_opt = networks.actor_optimizer or optax.adam(config.actor_lr)
    critic_opt = networks.critic_optimizer or optax.adam(config.critic_lr)
    return ddpg.TrainState(
        actor_params=actor_params, critic_params=critic_params, target_actor_params=actor_params,
        target_critic_params=critic_params, actor_opt_state=actor_opt.init(actor_params),
        critic_opt_state=critic_opt.init(critic_params), buffer=jnp.zeros(()), key=k_key,
        episode=jnp.int32(0), env_steps=jnp.int32(0), num_updates=jnp.int32(0))


def _batch(key, obs_size, feature_size):
    ks = jax.random.split(key, 8)
    normal = lambda i, n: jax.random.normal(ks[i], (BATCH, n))  # noqa: E731
    features = {}
    if feature_size:
        features = {"features": (normal(3, feature_size), normal(4, feature_size)),
                    "next_features": (normal(5, feature_size), normal(6, feature_size))}
    return ddpg.Transition(
        obs=normal(0, obs_size), action=jnp.tanh(normal(1, 2)), reward=normal(2, 1)[:, 0],
        next_obs=normal(7, obs_size), terminated=(normal(2, 1)[:, 0] > 1.0).astype(jnp.float32),
        truncated=jnp.zeros(BATCH), valid=jnp.ones(BATCH), **features)


def _networks(kind):
    if kind == "paper":
        config = arbitration.default_ddpg_config(80).replace(batch_size=BATCH)
        return config, arbitration.make_networks(config, 17), 17, 4
    config = ddpg.default_config().replace(batch_size=BATCH, actor_hidden=(32, 16), critic_hidden=(64, 64))
    return config, ddpg.make_networks(config, 6, 2), 6, 0


def _fused_step(config, networks, obs_size, interpret=True, xla_ops=False):
    spec = networks.fused

    def step(ts, batch, gate):
        packed = fu.pack(spec, ts, 2)
        inputs = fu.minibatch_inputs(batch, networks.features is not None)
        packed, metrics = fu.update(spec, packed, inputs, batch.reward, batch.terminated,
                                    fu.hyperparameters(spec, config), gate, interpret=interpret, xla_ops=xla_ops)
        return fu.unpack(spec, ts, packed, 2), metrics

    return step


def _with_spec(networks, **changes):
    return networks.replace(fused=dataclasses.replace(networks.fused, **changes))


# (row_block, rows_per_program): the one-program kernel over the whole batch, or in blocks of 16
# rows (gradients summed in a loop); the row-parallel kernels, 16 rows per program (2 programs);
# `xla_ops`: their arithmetic as XLA's ops on the flat matrices (`fused_update="packed"`);
# `split`: the actor's gradient as two row-parallel kernels (`FusedMLP.split_actor`).
@pytest.mark.parametrize("kind, row_block, rows, xla_ops, split", [
    ("paper", None, None, False, False), ("mlp", None, None, False, False), ("paper", 16, None, False, False),
    ("paper", None, 16, False, False), ("mlp", None, 16, False, False), ("paper", None, 16, True, False),
    ("mlp", None, 16, True, False), ("paper", None, 16, False, True), ("mlp", None, 16, False, True)])
def test_fused_update_equals_xla_update(kind, row_block, rows, xla_ops, split):
    config, networks, obs_size, feature_size = _networks(kind)
    networks = _with_spec(networks, row_block=row_block, rows_per_program=rows, split_actor=split)
    fu.check_networks(networks.fused, networks, networks.actor.init(jax.random.key(0)),
                      networks.critic.init(jax.random.key(1)), 2)
    xla = jax.jit(ddpg.make_update(config, networks))
    fused = jax.jit(_fused_step(config, networks, obs_size, xla_ops=xla_ops))
    ts_xla = ts_fused = _train_state(networks, config, jax.random.key(2), obs_size)
    keys = jax.random.split(jax.random.key(3), 5)
    for i, key in enumerate(keys):
        batch = _batch(key, obs_size, feature_size)
        gate = jnp.asarray(i % 3 != 0)  # the actor held back on some steps (its state kept)
        ts_xla, m_xla = xla(ts_xla, batch, gate)
        ts_fused, m_fused = fused(ts_fused, batch, gate)
        for name in ("critic_loss", "actor_loss", "q_mean"):
            np.testing.assert_allclose(m_fused[name], m_xla[name], rtol=1e-5, atol=1e-6, err_msg=name)
    chex.assert_trees_all_equal_structs(ts_fused.learner(), ts_xla.learner())
    chex.assert_trees_all_close(ts_fused.learner(), ts_xla.learner(), rtol=1e-4, atol=1e-6)
    # It learned: the critic moved, the actor moved on the gated steps, Adam counted them.
    assert not np.allclose(ts_fused.critic_params["params"]["Dense_1"]["kernel"],
                           networks.critic.init(jax.random.split(jax.random.key(2), 3)[1])["params"]["Dense_1"]["kernel"])
    counts = [leaf for path, leaf in jax.tree_util.tree_flatten_with_path(ts_fused.actor_opt_state)[0]
              if "count" in jax.tree_util.keystr(path)]
    assert [int(c) for c in counts] == [3]  # steps 1, 2, 4 of 0..4


def test_pack_unpack_round_trip_is_exact():
    config, networks, obs_size, _ = _networks("paper")
    ts = _train_state(networks, config, jax.random.key(4), obs_size)
    spec = dataclasses.replace(networks.fused, rows_per_program=None)  # the one-program kernel's layout
    back = fu.unpack(spec, ts, fu.pack(spec, ts, 2), 2)
    chex.assert_trees_all_equal(back.learner(), ts.learner())
    packed = fu.pack(spec, ts, 2)
    # Power-of-two widths >= 16; the critic's first kernel split into features and action rows.
    assert [w.shape for w in packed.critic[:3]] == [(16, 128), (16, 128), (128,)]
    assert packed.actor[-2].shape == (16, 16)
    assert fu.width(1) == 16 and fu.width(17) == 32 and fu.width(128) == 128


def test_flat_layout_round_trip_is_exact():
    # The row-parallel kernels' layout: one matrix per net, as wide as its widest layer.
    config, networks, obs_size, _ = _networks("paper")
    spec = dataclasses.replace(networks.fused, rows_per_program=16)
    ts = _train_state(networks, config, jax.random.key(4), obs_size)
    ts = ts.replace(critic_opt_state=jax.tree.map(lambda x: x + 0.5 if x.dtype == jnp.float32 else x,
                                                  ts.critic_opt_state))  # nonzero moments, to see them placed
    packed = fu.pack(spec, ts, 2)
    chex.assert_trees_all_equal(fu.unpack(spec, ts, packed, 2).learner(), ts.learner())
    la, lc = packed.layout
    # Critic: W_x (16 x 128), W_a, b_0, W_1 (128 x 128), b_1, W_2 transposed (1 -> 16 rows x 128), b_2.
    assert [(e.rows, e.cols, e.transposed) for e in lc.entries] == [
        (16, 128, False), (16, 128, False), (1, 128, False), (128, 128, False), (1, 128, False),
        (16, 128, True), (1, 16, False)]
    assert (lc.height, lc.width) == (179, 128) and packed.critic[0].shape == (179, 128)
    assert (la.height, la.width) == (68, 16)
    w2 = ts.critic_params["params"]["Dense_2"]["kernel"]  # (128, 1)
    np.testing.assert_array_equal(packed.critic[0][162], w2[:, 0])
    np.testing.assert_array_equal(packed.critic[0][163:178], 0.0)
    # Nothing outside the slots: the mask covers every nonzero entry of every packed matrix.
    for layout, mats in ((lc, (packed.critic, packed.critic_mu, packed.critic_nu)), (la, (packed.actor,))):
        for (m,) in mats:
            assert not np.any(np.asarray(m)[~layout.mask()])
    # Acting reads the actor from the matrix as the parameters it came from.
    chex.assert_trees_all_equal(fu.actor_params(spec, ts.actor_params, packed), ts.actor_params)


@pytest.mark.parametrize("kind", ["paper"])  # (the MLP networks' update parity is above)
def test_training_with_fused_kernel_equals_xla(kind):
    env = PointMass(max_steps=12)
    base = ddpg.default_config().replace(
        num_episodes=4, episode_length=env.max_steps, warmup_episodes=1, actor_delay_episodes=1,
        buffer_size=512, batch_size=16, actor_hidden=(16, 16), critic_hidden=(32, 32))
    networks = None
    if kind == "paper":  # the paper's networks with their cached features, on the point mass
        networks = arbitration.make_networks(base, env.observation_size)
    runs = {}
    for mode in ("off", "interpret", "packed"):
        fns = ddpg.make_train_fns(base.replace(fused_update=mode), env, networks=networks)
        runs[mode] = jax.jit(lambda k, fns=fns: fns.run_episodes(fns.init(k), 4, 0))(jax.random.key(5))
    s_off, m_off = runs["off"]
    for mode in ("interpret", "packed"):
        s_fused, m_fused = runs[mode]
        assert int(s_fused.num_updates) == int(s_off.num_updates) > 0
        chex.assert_trees_all_close(s_fused.learner(), s_off.learner(), rtol=1e-3, atol=1e-5)
        chex.assert_trees_all_close(m_fused, m_off, rtol=1e-3, atol=1e-5)
        assert not np.allclose(m_fused["critic_loss"][1:], 0.0)
        # The same exploration: the kernel's noise (drawn a step ahead, "interpret") comes from the
        # same keys, so every stored action matches and the key ends where XLA's run left it.
        chex.assert_trees_all_equal(jax.random.key_data(s_fused.key), jax.random.key_data(s_off.key))
        np.testing.assert_allclose(s_fused.buffer.data.action, s_off.buffer.data.action, rtol=0, atol=1e-4)
        assert int(s_fused.buffer.size) == int(s_off.buffer.size) > 0


@pytest.mark.parametrize("row_block, rows, split", [(None, None, False), (16, None, False), (None, 16, False),
                                                   (None, 16, True)])
def test_fused_update_lowers_to_triton_kernels_for_cuda(row_block, rows, split):
    config, networks, obs_size, feature_size = _networks("paper")
    networks = _with_spec(networks, row_block=row_block, rows_per_program=rows, split_actor=split)
    step = _fused_step(config, networks, obs_size, interpret=False)
    stack = lambda tree: jax.tree.map(lambda x: jnp.stack([x] * 3), tree)  # noqa: E731
    ts = stack(_train_state(networks, config, jax.random.key(6), obs_size))
    batch = stack(_batch(jax.random.key(7), obs_size, feature_size))
    text = jax.jit(jax.vmap(step, (0, 0, None))).trace(ts, batch, True).lower(lowering_platforms=("cuda",)).as_text()
    if rows is None:  # one kernel for the three seeds' whole update, a program per seed
        assert text.count("xla.gpu.triton") == 1
        assert "grid_x = 3" in text
    elif split:  # the critic's kernel, then the actor's two, each BATCH / 16 programs per seed
        assert text.count("xla.gpu.triton") == 3
        assert text.count(f"grid_x = {BATCH // rows}") == 3 and text.count("grid_y = 3") == 3
        assert text.index("ddpg_critic_rows") < text.index("ddpg_actor_dq") < text.index("ddpg_actor_back")
    else:  # the critic's kernel, then the actor's, each BATCH / 16 programs per seed
        assert text.count("xla.gpu.triton") == 2
        assert text.count(f"grid_x = {BATCH // rows}") == 2 and text.count("grid_y = 3") == 2
        assert text.index("ddpg_critic_rows") < text.index("ddpg_actor_rows")


def test_training_program_picks_the_kernel_on_cuda_only():
    env = PointMass(max_steps=8)
    config = ddpg.default_config().replace(num_episodes=2, episode_length=8, warmup_episodes=1, buffer_size=64,
                                           batch_size=16, actor_hidden=(16,), critic_hidden=(16,), fused_update="on")
    fns = ddpg.make_train_fns(config, env)
    traced = jax.jit(lambda k: fns.run_episodes(fns.init(k), 2, 0)).trace(jax.random.key(0))
    assert "xla.gpu.triton" in traced.lower(lowering_platforms=("cuda",)).as_text()
    assert "triton" not in traced.lower(lowering_platforms=("cpu",)).as_text()
    off = ddpg.make_train_fns(config.replace(fused_update="off"), env)
    text = jax.jit(lambda k: off.run_episodes(off.init(k), 2, 0)).trace(jax.random.key(0)).lower(
        lowering_platforms=("cuda",)).as_text()
    assert "triton" not in text
    # "packed": the kernels' flat matrices through XLA's ops, no kernel on any platform.
    packed = ddpg.make_train_fns(config.replace(fused_update="packed"), env)
    traced = jax.jit(lambda k: packed.run_episodes(packed.init(k), 2, 0)).trace(jax.random.key(0))
    assert "triton" not in traced.lower(lowering_platforms=("cuda",)).as_text()
    # A batch the kernel does not take: XLA's update, also on CUDA.
    odd = ddpg.make_train_fns(config.replace(batch_size=24), env)
    text = jax.jit(lambda k: odd.run_episodes(odd.init(k), 2, 0)).trace(jax.random.key(0)).lower(
        lowering_platforms=("cuda",)).as_text()
    assert "triton" not in text


def test_fused_update_is_off_by_default():
    # XLA's update is the faster one on an H100 (benchmarks/RESULTS.md); the kernel is opt-in.
    assert ddpg.default_config().fused_update == "off"
    assert arbitration.default_ddpg_config(80).fused_update == "off"


def test_bad_fused_settings_are_named():
    with pytest.raises(ValueError, match="fused_update='fast'"):
        ddpg.default_config().replace(fused_update="fast").validate()
    for mode in ("interpret", "packed"):
        with pytest.raises(ValueError, match="batch_size=24"):
            ddpg.default_config().replace(fused_update=mode, batch_size=24).validate()
    config, networks, _, _ = _networks("paper")
    actor, critic = networks.actor.init(jax.random.key(0)), networks.critic.init(jax.random.key(1))
    with pytest.raises(ValueError, match="Dense_9"):
        fu.check_networks(fu.FusedMLP(("Dense_0", "Dense_9"), ("Dense_0",)), networks, actor, critic, 2)
    with pytest.raises(ValueError, match="Dense_3.*neither"):  # the actor's last layer left out
        fu.check_networks(fu.FusedMLP(("Dense_0", "Dense_1", "Dense_2"), ("Dense_0", "Dense_1", "Dense_2")),
                          networks.replace(fused=None), actor, critic, 16)
    with pytest.raises(ValueError, match="16 outputs, expected 2"):
        fu.check_networks(fu.FusedMLP(("Dense_0", "Dense_1", "Dense_2"), ("Dense_0", "Dense_1", "Dense_2")),
                          networks, actor, critic, 2)
    step = _fused_step(config, _with_spec(networks, row_block=24, rows_per_program=None), 17)
    ts = _train_state(networks, config, jax.random.key(2), 17)
    with pytest.raises(ValueError, match="row_block=24"):
        step(ts, _batch(jax.random.key(3), 17, 4), True)
    step = _fused_step(config, _with_spec(networks, rows_per_program=24), 17)
    with pytest.raises(ValueError, match="rows_per_program=24"):
        step(ts, _batch(jax.random.key(3), 17, 4), True)
    step = _fused_step(config, _with_spec(networks, rows_per_program=None), 17, xla_ops=True)
    with pytest.raises(ValueError, match="xla_ops needs the row-parallel layout"):
        step(ts, _batch(jax.random.key(3), 17, 4), True)
    rows_spec = dataclasses.replace(networks.fused, rows_per_program=16)
    inputs = fu.minibatch_inputs(_batch(jax.random.key(3), 17, 4), True)
    with pytest.raises(ValueError, match="packed without it"):  # a learner packed for the other kernel
        fu.update(rows_spec, fu.pack(dataclasses.replace(rows_spec, rows_per_program=None), ts, 2), inputs,
                  jnp.zeros(BATCH), jnp.zeros(BATCH), fu.hyperparameters(rows_spec, config), True, interpret=True)
    # Replacing an optimiser drops the spec, which restated it.
    assert networks.replace(actor_optimizer=optax.sgd(0.1)).fused is None
    assert networks.replace(actor_params=actor).fused is networks.fused
