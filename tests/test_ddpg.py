"""Tests for arbjax.ddpg: hand-worked golden values, then probe problems."""

from __future__ import annotations

import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from probe_envs import Bandit, PointMass

from arbjax import ddpg
from arbjax.agent.rows import Rows


def small_config(**changes) -> ddpg.DDPGConfig:
    config = ddpg.default_config().replace(
        num_episodes=6,
        episode_length=30,
        warmup_episodes=2,
        buffer_size=1000,
        batch_size=16,
        actor_hidden=(16,),
        critic_hidden=(16,),
    )
    return config.replace(**changes)


# The config of the chunk, phase, delay and frozen-layer tests: they share its programs (the
# persistent cache keys a program by its HLO, so the same config and function names compile once).
# Its 2 warm-up episodes and 1 delay episode end inside a 3-episode chunk.
SHARED = small_config(num_episodes=6, warmup_episodes=2, actor_delay_episodes=1)


def assert_trees_equal(a, b) -> None:
    """Bit-for-bit equality of two pytrees (typed keys compared by their data)."""

    def data(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jax.random.key_data(x)
        return x

    a, b = jax.tree.map(data, a), jax.tree.map(data, b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def success_rate(env: PointMass, policy, key: jax.Array, n: int = 200) -> jax.Array:
    """Fraction of ``n`` episodes reaching the goal; ``policy(obs, key) -> action``."""

    def episode(key):
        key_reset, key_policy = jax.random.split(key)
        state = env.reset(key_reset)

        def body(carry, key_step):
            state, alive = carry
            next_state = env.step(state, policy(state.obs, key_step))
            state = jax.tree.map(lambda a, b: jnp.where(alive > 0, a, b), next_state, state)
            return (state, alive * (1.0 - next_state.done)), None

        keys = jax.random.split(key_policy, env.max_steps)
        (state, _), _ = jax.lax.scan(body, (state, jnp.float32(1.0)), keys)
        return state.info["terminated"]

    return jnp.mean(jax.vmap(episode)(jax.random.split(key, n)))


def test_config_static_fields_are_not_leaves():
    config = ddpg.default_config()
    leaves = jax.tree.leaves(config)
    # Only the numeric hyperparameters are traced, in field order.
    assert leaves == [
        config.actor_lr,
        config.critic_lr,
        config.gamma,
        config.tau,
        config.exploration_noise,
    ]
    assert config.replace(batch_size=7).batch_size == 7
    assert config.batch_size == 128  # replace did not mutate
    assert config.validate() is config


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"batch_size": -3}, "batch_size=-3"),
        ({"num_episodes": 0}, "num_episodes=0"),
        ({"episode_length": 2.5}, "episode_length=2.5"),
        ({"updates_per_step": True}, "updates_per_step=True"),
        ({"warmup_episodes": 0}, "warmup_episodes=0"),
        ({"warmup_episodes": 300}, "warmup_episodes=300"),
        ({"buffer_size": 64}, "buffer_size=64: .*batch_size=128"),
        ({"buffer_size": 150, "batch_size": 100}, "buffer_size=150: .*episode_length=200"),
        ({"actor_hidden": (64, 0)}, r"actor_hidden=\(64, 0\)"),
        ({"critic_hidden": [64]}, r"critic_hidden=\[64\]"),
        ({"unroll": 0}, "unroll=0"),
        ({"gamma": 1.5}, "gamma=1.5"),
        ({"gamma": -0.1}, "gamma=-0.1"),
        ({"tau": 0.0}, "tau=0.0"),
        ({"actor_lr": float("nan")}, "actor_lr=nan"),
        ({"critic_lr": float("inf")}, "critic_lr=inf"),
        ({"critic_lr": -1e-3}, "critic_lr=-0.001"),
        ({"exploration_noise": -0.1}, "exploration_noise=-0.1"),
        ({"gamma": np.array([0.9, 1.5])}, r"gamma=array\(\[0.9, 1.5\]\)"),
    ],
)
def test_validate_names_the_bad_value(changes, message):
    config = ddpg.default_config().replace(**changes)
    with pytest.raises(ValueError, match=message):
        config.validate()
    # make_train validates before touching the environment or tracing anything.
    with pytest.raises(ValueError, match=message):
        ddpg.make_train(config, env=None)


def test_polyak_update_hand_worked():
    target = {"w": jnp.array([1.0, 2.0]), "b": jnp.array(0.0)}
    online = {"w": jnp.array([3.0, -2.0]), "b": jnp.array(8.0)}
    new = ddpg.polyak_update(target, online, 0.25)
    # 0.25 * 3 + 0.75 * 1 = 1.5;  0.25 * -2 + 0.75 * 2 = 1.0;  0.25 * 8 + 0.75 * 0 = 2.0
    chex.assert_trees_all_close(new, {"w": jnp.array([1.5, 1.0]), "b": jnp.array(2.0)})
    # tau = 1 copies the online parameters (a hard update).
    chex.assert_trees_all_close(ddpg.polyak_update(target, online, 1.0), online)


def test_td_target_hand_worked():
    reward = jnp.array([1.0, 1.0, -2.0])
    terminated = jnp.array([0.0, 1.0, 0.0])
    next_q = jnp.array([10.0, 10.0, 4.0])
    # 1 + 0.9 * 10 = 10;  terminal: 1 + 0 = 1;  -2 + 0.9 * 4 = 1.6
    chex.assert_trees_all_close(ddpg.td_target(reward, terminated, next_q, 0.9), jnp.array([10.0, 1.0, 1.6]))


def constant_critic_networks() -> ddpg.DDPGNetworks:
    """Q(s, a) = c for a scalar parameter c; a linear tanh actor; SGD for the critic."""
    return ddpg.DDPGNetworks(
        actor=ddpg.FeedForwardNetwork(
            init=lambda key: {"w": jnp.zeros((1, 2))},
            apply=lambda p, obs: jnp.tanh(obs @ p["w"]),
        ),
        critic=ddpg.FeedForwardNetwork(
            init=lambda key: {"c": jnp.zeros(())},
            apply=lambda p, obs, action: jnp.broadcast_to(p["c"], obs.shape[:-1]),
        ),
        critic_optimizer=optax.sgd(0.1),
    )


def test_update_truncation_bootstraps_termination_zeroes():
    config = small_config(gamma=0.5, tau=0.25)
    networks = constant_critic_networks()
    fns = ddpg.make_train_fns(config, Bandit(), networks=networks)
    state = fns.init(jax.random.key(0))
    state = state.replace(target_critic_params={"c": jnp.array(4.0)})
    batch = ddpg.Transition(
        obs=jnp.ones((2, 1)),
        action=jnp.zeros((2, 2)),
        reward=jnp.array([1.0, 2.0]),
        next_obs=jnp.ones((2, 1)),
        terminated=jnp.array([0.0, 1.0]),
        truncated=jnp.array([1.0, 0.0]),
        valid=jnp.ones(2),
    )
    new, metrics = jax.jit(ddpg.make_update(config, networks))(state, batch)
    # Targets: truncated row bootstraps, 1 + 0.5 * Q'=4 -> 3; terminated row -> 2.
    # (Zeroing on truncation would give [1, 2], loss 2.5; bootstrapping on
    # termination [3, 4], loss 12.5; both swapped [1, 4], loss 8.5.)
    # Q = c = 0: loss = ((0 - 3)^2 + (0 - 2)^2) / 2 = 6.5.
    np.testing.assert_allclose(metrics["critic_loss"], 6.5, rtol=1e-6)
    # dL/dc = 2 * mean(c - y) = 2 * (-3 - 2) / 2 = -5;  SGD(0.1): c = 0 - 0.1 * -5 = 0.5.
    np.testing.assert_allclose(new.critic_params["c"], 0.5, rtol=1e-6)
    # Polyak: c' = 4 + 0.25 * (0.5 - 4) = 3.125.
    np.testing.assert_allclose(new.target_critic_params["c"], 3.125, rtol=1e-6)
    # The constant critic gives the actor no gradient; -Q(s, mu(s)) = -0.5 (new critic).
    np.testing.assert_allclose(metrics["actor_loss"], -0.5, rtol=1e-6)
    chex.assert_trees_all_close(new.actor_params, state.actor_params)
    assert_trees_equal(new.buffer, state.buffer)


def scalar_transitions(values, valid) -> ddpg.Transition:
    values = jnp.asarray(values, jnp.float32)
    return ddpg.Transition(
        obs=values[:, None],
        action=jnp.stack([values, -values], -1),
        reward=values,
        next_obs=values[:, None] + 0.5,
        terminated=jnp.zeros_like(values),
        truncated=jnp.zeros_like(values),
        valid=jnp.asarray(valid, jnp.float32),
    )


def test_replay_buffer_wraparound_hand_worked():
    example = jax.tree.map(lambda x: x[0], scalar_transitions([0.0], [1.0]))
    buffer = ddpg.replay_buffer_init(example, capacity=5)
    chex.assert_shape(buffer.data.action, (5, 2))
    add = jax.jit(ddpg.replay_buffer_add)

    buffer = add(buffer, scalar_transitions([1, 2, 3], [1, 1, 1]))
    # Slots 0, 1, 2 written; pointer = 3; size = 3.
    np.testing.assert_array_equal(buffer.data.reward, [1, 2, 3, 0, 0])
    assert (int(buffer.pointer), int(buffer.size)) == (3, 3)

    buffer = add(buffer, scalar_transitions([4, 5, 6, 7], [1, 1, 1, 0]))
    # Three valid rows go to (3 + [0, 1, 2]) % 5 = slots 3, 4, 0; 7 is masked and
    # dropped (it must not overwrite slot 1, which is live data now the buffer is full).
    # pointer = (3 + 3) % 5 = 1; size = min(3 + 3, 5) = 5.
    np.testing.assert_array_equal(buffer.data.reward, [6, 2, 3, 4, 5])
    np.testing.assert_array_equal(buffer.data.action[:, 1], [-6, -2, -3, -4, -5])
    np.testing.assert_array_equal(buffer.data.next_obs[:, 0], [6.5, 2.5, 3.5, 4.5, 5.5])
    assert (int(buffer.pointer), int(buffer.size)) == (1, 5)

    buffer = add(buffer, scalar_transitions([8, 9, 10], [1, 0, 1]))
    # Valid mask [1, 0, 1]: cumsum - 1 = [0, -, 1] -> slots 1, 2; pointer = 3.
    np.testing.assert_array_equal(buffer.data.reward, [6, 8, 10, 4, 5])
    assert (int(buffer.pointer), int(buffer.size)) == (3, 5)


def test_replay_buffer_samples_only_filled_slots():
    example = jax.tree.map(lambda x: x[0], scalar_transitions([0.0], [1.0]))
    buffer = ddpg.replay_buffer_init(example, capacity=8)
    buffer = ddpg.replay_buffer_add(buffer, scalar_transitions([1, 2, 3], [1, 1, 1]))
    batch = jax.jit(ddpg.replay_buffer_sample, static_argnums=2)(buffer, jax.random.key(0), 256)
    chex.assert_shape(batch.obs, (256, 1))
    # Rows stay whole and come from the three filled slots, each of them drawn.
    assert set(np.asarray(batch.reward).tolist()) == {1.0, 2.0, 3.0}
    np.testing.assert_array_equal(batch.action[:, 0], batch.reward)
    np.testing.assert_array_equal(batch.next_obs[:, 0], batch.reward + 0.5)


def test_an_episodes_minibatches_are_drawn_at_once_from_filled_slots():
    """The training program draws every minibatch of an episode before it (the buffer does not
    change during it): indices of any shape, each a filled slot, each slot drawn about equally
    often; gathering them gives whole rows, as `replay_buffer_sample` does."""
    example = jax.tree.map(lambda x: x[0], scalar_transitions([0.0], [1.0]))
    buffer = ddpg.replay_buffer_init(example, capacity=8)
    buffer = ddpg.replay_buffer_add(buffer, scalar_transitions([1, 2, 3, 4], [1, 1, 1, 1]))
    index = jax.jit(ddpg.replay_buffer_indices, static_argnums=2)(buffer, jax.random.key(1), (80, 2, 64))
    chex.assert_shape(index, (80, 2, 64))
    counts = np.bincount(np.asarray(index).ravel(), minlength=8)
    assert counts[4:].sum() == 0
    # 10,240 draws over 4 slots: each near 2,560 (binomial sd ~44).
    np.testing.assert_allclose(counts[:4], 2560, atol=250)
    batch = ddpg.replay_buffer_gather(buffer, index[3])
    chex.assert_shape(batch.obs, (2, 64, 1))
    np.testing.assert_array_equal(batch.action[..., 0], batch.reward)
    np.testing.assert_array_equal(batch.reward, np.asarray(index[3]) + 1.0)


@pytest.mark.slow
def test_bandit_learns_optimal_action_and_value():
    env = Bandit(optimum=(0.4, -0.2))
    config = ddpg.default_config().replace(
        num_episodes=300,
        episode_length=1,
        warmup_episodes=20,
        updates_per_step=8,
        buffer_size=1000,
        batch_size=64,
        actor_hidden=(32,),
        critic_hidden=(64, 64),
        actor_lr=3e-3,
        critic_lr=3e-3,
        tau=0.05,
        exploration_noise=0.2,
    )
    networks = ddpg.make_networks(config, env.observation_size, env.action_size)
    train = ddpg.make_train(config, env, networks=networks)
    state, metrics = jax.jit(jax.vmap(train))(jax.random.split(jax.random.key(0), 4))
    obs = jnp.ones((1,))
    actions = jax.vmap(networks.actor.apply, (0, None))(state.actor_params, obs)
    q = jax.vmap(networks.critic.apply, (0, None, None))

    # Every seed's deterministic action is within 0.1 of a* = (0.4, -0.2).
    np.testing.assert_array_less(jnp.abs(actions - env.optimum), 0.1)
    # Q(s, a*) is close to the optimum Q* = 0, and Q(s, 0) to Q*(s, 0) = -(0.16 + 0.04).
    np.testing.assert_array_less(jnp.abs(q(state.critic_params, obs, env.optimum)), 0.05)
    np.testing.assert_array_less(jnp.abs(q(state.critic_params, obs, jnp.zeros(2)) + 0.2), 0.05)
    chex.assert_shape(metrics["episode_return"], (4, 300))
    np.testing.assert_array_equal(metrics["episode_length"], 1)
    np.testing.assert_array_equal(metrics["terminated"], 1)
    # 8 updates per step from episode 20 on, none before.
    np.testing.assert_array_equal(metrics["num_updates"][:, :20], 0)
    np.testing.assert_array_equal(metrics["num_updates"][:, 20:], 8)
    np.testing.assert_array_equal(state.num_updates, 280 * 8)


@pytest.mark.slow
def test_point_mass_reaches_goal():
    env = PointMass()
    config = ddpg.default_config().replace(
        num_episodes=150,
        episode_length=env.max_steps,
        warmup_episodes=5,
        buffer_size=10_000,
        batch_size=64,
        actor_hidden=(64, 64),
        critic_hidden=(64, 64),
        actor_lr=1e-3,
        critic_lr=1e-3,
        gamma=0.95,
        tau=0.01,
        exploration_noise=0.4,
    )
    fns = ddpg.make_train_fns(config, env)
    networks = ddpg.make_networks(config, env.observation_size, env.action_size)
    keys = jax.random.split(jax.random.key(1), 2)
    # The initial actors come out of the training program (`train` begins with `init`).
    (state, metrics), initial_actor = jax.jit(jax.vmap(lambda k: (fns.train(k), fns.init(k).actor_params)))(keys)

    key_eval = jax.random.key(123)

    # One compiled evaluation for the trained and the initial actors of both seeds.
    @jax.jit
    @jax.vmap
    def greedy_success(params):
        return success_rate(env, lambda obs, key: networks.actor.apply(params, obs), key_eval)

    success = np.asarray(greedy_success(state.actor_params))
    initial_success = np.asarray(greedy_success(initial_actor))
    random_success = jax.jit(lambda key: success_rate(
        env, lambda obs, key: jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0), key))(key_eval)
    assert np.all(success >= 0.8), success
    assert np.all(initial_success < 0.2), initial_success
    assert random_success < 0.3, random_success
    # Training episodes (with noise) also end by termination at the end of training.
    assert np.all(metrics["terminated"][:, -10:].mean(-1) >= 0.8)
    # env metrics are summed over valid steps: "reached" counts the terminal step once.
    np.testing.assert_array_equal(metrics["env/reached"], metrics["terminated"])


@pytest.mark.slow
def test_relabel_hook_sets_buffer_rewards_and_sees_extras():
    env = PointMass()
    config = small_config(num_episodes=3, warmup_episodes=3, episode_length=env.max_steps)
    key = jax.random.key(3)

    def constant(episode, final_state):
        del final_state
        return jnp.full(episode.reward.shape, 7.0)

    state, metrics = jax.jit(ddpg.make_train(config, env, relabel=constant))(key)
    size = int(state.buffer.size)
    # Only valid steps were written: one per step of each (possibly short) episode.
    assert size == int(jnp.sum(metrics["episode_length"])) == int(state.env_steps)
    np.testing.assert_array_equal(state.buffer.data.reward[:size], 7.0)
    np.testing.assert_array_equal(metrics["relabelled_return"], 7.0 * metrics["episode_length"])

    def from_extras(episode, final_state):
        # The env reward recomputed from the goal the env put in info["extras"], and
        # the final env state's step count, which is the episode length.
        distance = jnp.linalg.norm(episode.next_obs[:, :2] - episode.extras["goal"], axis=-1)
        return -distance + final_state.data["step"]

    extras_state, relabelled = jax.jit(ddpg.make_train(config, env, relabel=from_extras))(key)
    length = relabelled["episode_length"]
    np.testing.assert_allclose(
        relabelled["relabelled_return"], relabelled["episode_return"] + length * length, rtol=1e-5
    )
    # Same seed and no updates yet, so the same transitions: only the rewards differ.
    np.testing.assert_array_equal(extras_state.buffer.data.obs, state.buffer.data.obs)
    np.testing.assert_array_equal(relabelled["episode_return"], metrics["episode_return"])

    with pytest.raises(ValueError, match="relabel must return shape"):
        jax.eval_shape(ddpg.make_train(config, env, relabel=lambda e, s: jnp.sum(e.reward)), key)


def test_episode_flags_in_buffer():
    env = PointMass(max_steps=12, goal_radius=0.5)
    config = small_config(num_episodes=40, warmup_episodes=40, episode_length=12, exploration_noise=1.0)
    state, metrics = jax.jit(ddpg.make_train(config, env))(jax.random.key(4))
    size = int(state.buffer.size)
    data = jax.tree.map(lambda x: np.asarray(x[:size]), state.buffer.data)
    ends = np.cumsum(np.asarray(metrics["episode_length"])) - 1
    last = np.zeros(size, bool)
    last[ends] = True
    # Terminated exactly at goal arrivals, truncated exactly at the ends of the
    # other episodes; both only on an episode's last step; every stored row valid.
    distance = np.linalg.norm(data.next_obs[:, :2] - data.next_obs[:, 2:], axis=-1)
    np.testing.assert_array_equal(data.terminated, distance < env.goal_radius)
    np.testing.assert_array_equal(data.terminated + data.truncated, last)
    np.testing.assert_array_equal(data.valid, 1.0)
    assert 0 < data.terminated.sum() < len(ends)  # some of each kind
    # Consecutive rows within an episode chain: next_obs of t is obs of t + 1.
    chain = ~last[:-1]
    np.testing.assert_array_equal(data.next_obs[:-1][chain], data.obs[1:][chain])


@pytest.mark.slow
def test_chunked_run_equals_uninterrupted():
    env = PointMass()
    config = SHARED
    fns = ddpg.make_train_fns(config, env)
    key = jax.random.key(5)
    full_state, full_metrics = jax.jit(fns.train)(key)

    run = chex.assert_max_traces(fns.run_episodes, n=1)
    run = jax.jit(run, static_argnums=1)
    state = jax.jit(fns.init)(key)
    chunks = []
    for num in (3, 3):  # the first chunk straddles the end of warm-up
        state, metrics = run(state, num)
        chunks.append(metrics)
    chunked_metrics = jax.tree.map(lambda *x: jnp.concatenate(x), *chunks)

    assert_trees_equal(state, full_state)
    assert_trees_equal(chunked_metrics, full_metrics)
    assert int(state.episode) == 6
    assert int(state.num_updates) > 0


@pytest.mark.slow
def test_vmap_seeds_are_independent_without_key_reuse():
    env = PointMass()
    config = SHARED  # one seed: test_chunked_run_equals_uninterrupted's program
    train = ddpg.make_train(config, env)
    keys = jax.random.split(jax.random.key(6), 3)
    key_1 = jax.random.split(jax.random.key(6), 3)[1]  # a fresh copy of keys[1]
    with jax.debug_key_reuse(True):
        state, metrics = jax.jit(jax.vmap(train))(keys)
        _, single_metrics = jax.jit(train)(key_1)
    chex.assert_tree_all_finite((state.actor_params, state.critic_params, metrics))
    # Different seeds: different initial parameters and different episodes.
    kernels = np.asarray(state.actor_params["params"]["Dense_0"]["kernel"])
    returns = np.asarray(metrics["episode_return"])
    for i in range(3):
        for j in range(i + 1, 3):
            assert not np.allclose(kernels[i], kernels[j])
            assert not np.allclose(returns[i], returns[j])
    # Seed 1 under vmap is seed 1 alone (up to batched float arithmetic).
    np.testing.assert_allclose(returns[1], single_metrics["episode_return"], rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(metrics["episode_length"][1], single_metrics["episode_length"])


@pytest.mark.slow
def test_vmap_over_traced_hyperparameters():
    env = Bandit()
    configs = [small_config(episode_length=1, num_episodes=4, actor_lr=lr) for lr in (1e-4, 1e-2)]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *configs)
    stacked.validate()

    def train(config, key):
        return ddpg.make_train(config, env)(key)

    keys = jnp.stack([jax.random.key(8)] * 2)  # same seed: only actor_lr differs
    state, _ = jax.jit(jax.vmap(train))(stacked, keys)
    initial = ddpg.make_train_fns(configs[0], env).init(jax.random.key(8))
    kernel0 = initial.actor_params["params"]["Dense_1"]["kernel"]
    kernels = state.actor_params["params"]["Dense_1"]["kernel"]
    moved = [float(jnp.max(jnp.abs(kernels[i] - kernel0))) for i in range(2)]
    # Two Adam steps move a weight by about lr each: ~2e-4 against ~2e-2.
    assert 0 < 20 * moved[0] < moved[1], moved


@pytest.mark.slow
def test_pretrained_params_and_frozen_layers():
    env = PointMass()
    config = small_config(num_episodes=4, warmup_episodes=1)
    default = ddpg.make_networks(config, env.observation_size, env.action_size)
    pretrained = jax.tree.map(lambda x: x + 0.1, default.actor.init(jax.random.key(42)))
    # Freeze the first (head) layer of the actor; train the rest with Adam.
    params = pretrained["params"]
    labels = {
        "params": {
            "Dense_0": jax.tree.map(lambda _: "frozen", params["Dense_0"]),
            "Dense_1": jax.tree.map(lambda _: "train", params["Dense_1"]),
        }
    }
    actor_optimizer = optax.multi_transform(
        {"train": optax.adam(1e-3), "frozen": optax.set_to_zero()}, labels
    )
    networks = default.replace(actor_params=pretrained, actor_optimizer=actor_optimizer)
    fns = ddpg.make_train_fns(config, env, networks=networks)
    initial = fns.init(jax.random.key(9))
    assert_trees_equal(initial.actor_params, pretrained)
    assert_trees_equal(initial.target_actor_params, pretrained)

    state, _ = jax.jit(fns.train)(jax.random.key(9))
    assert int(state.num_updates) > 0
    for params in (state.actor_params, state.target_actor_params):
        assert_trees_equal(params["params"]["Dense_0"], pretrained["params"]["Dense_0"])
        assert not np.allclose(
            params["params"]["Dense_1"]["kernel"], pretrained["params"]["Dense_1"]["kernel"]
        )


@pytest.mark.slow
def test_jit_shapes_and_finiteness():
    env = PointMass()
    config = SHARED  # test_chunked_run_equals_uninterrupted's program
    state, metrics = jax.jit(ddpg.make_train(config, env))(jax.random.key(10))
    for name in (
        "episode_return",
        "relabelled_return",
        "episode_length",
        "terminated",
        "num_updates",
        "critic_loss",
        "actor_loss",
        "q_mean",
        "env/reached",
        "env/distance",
    ):
        chex.assert_shape(metrics[name], (6,))
    chex.assert_tree_all_finite((state.actor_params, state.critic_params, state.buffer, metrics))
    # The default relabel keeps the env rewards.
    np.testing.assert_array_equal(metrics["relabelled_return"], metrics["episode_return"])
    size = int(state.buffer.size)
    assert size == int(jnp.sum(metrics["episode_length"]))
    assert np.all(state.buffer.data.reward[:size] < 0)
    chex.assert_shape(state.buffer.data.obs, (config.buffer_size, env.observation_size))
    # Losses are reported only for episodes with updates.
    np.testing.assert_array_equal(metrics["critic_loss"][:2], 0.0)
    assert np.all(metrics["critic_loss"][2:] > 0)
    np.testing.assert_array_equal(metrics["num_updates"], [0, 0, *metrics["episode_length"][2:]])
    assert int(state.num_updates) == int(jnp.sum(metrics["num_updates"]))


@pytest.mark.slow
def test_actor_waits_while_the_critic_warms_up():
    env = PointMass()
    config = SHARED
    fns = ddpg.make_train_fns(config, env)
    state = jax.jit(fns.init)(jax.random.key(9))
    run = jax.jit(fns.run_episodes, static_argnums=1)  # test_chunked_run_equals_uninterrupted's program
    # Episodes 1-2: warm-up, nothing learns; episode 3: the critic learns, the actor waits.
    after_delay, metrics = run(state, 3)
    np.testing.assert_array_equal(metrics["num_updates"][:2], 0)
    assert int(metrics["num_updates"][2]) > 0
    assert_trees_equal(after_delay.actor_params, state.actor_params)
    assert_trees_equal(after_delay.target_actor_params, state.target_actor_params)
    assert_trees_equal(after_delay.actor_opt_state, state.actor_opt_state)
    moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), after_delay.critic_params, state.critic_params)
    assert max(jax.tree.leaves(moved)) > 0
    after_both, _ = run(after_delay, 3)  # episodes 4-6: both learn
    moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), after_both.actor_params, state.actor_params)
    assert max(jax.tree.leaves(moved)) > 0


@pytest.mark.slow
def test_known_start_episode_skips_masked_work_with_the_same_result():
    env = PointMass()
    config = SHARED  # test_chunked_run_equals_uninterrupted's programs, but for the two phased chunks
    fns = ddpg.make_train_fns(config, env)
    key = jax.random.key(11)
    state = jax.jit(fns.init)(key)
    auto = jax.jit(fns.run_episodes, static_argnums=1)  # no known start: every episode's work masked
    want, first = auto(state, 3)
    want, second = auto(want, 3)
    want_metrics = jax.tree.map(lambda *m: jnp.concatenate(m), first, second)
    train = jax.jit(fns.train)  # init, then the episodes from a known start (0)
    got, got_metrics = train(key)
    assert_trees_equal(got, want)
    # Chunks of a phased run compose like unphased ones (3 + 3 straddles every boundary: the first
    # chunk holds the warm-up's end and ends at the delay's).
    phased = jax.jit(lambda s, start, n: fns.run_episodes(s, n, start), static_argnums=(1, 2))
    mid, m1 = phased(state, 0, 3)
    end, m2 = phased(mid, 3, 3)
    assert_trees_equal(end, want)
    for name in want_metrics:
        np.testing.assert_allclose(np.concatenate([m1[name], m2[name]]), want_metrics[name], rtol=1e-5, atol=1e-6,
                                   err_msg=name)
        np.testing.assert_allclose(got_metrics[name], want_metrics[name], rtol=1e-5, atol=1e-6, err_msg=name)
    # The warm-up episodes run no update: the run is two episode loops (2 warm-up episodes, then
    # 4), and no step tests a predicate (a per-step cond made a GPU's host read it). The episode
    # loops are the while loops that carry the replay buffer (f32[buffer_size, obs]) and do not run
    # an episode's steps. (The program is the one `train` ran: lowering it compiles nothing.)
    hlo = train.lower(key).compile().as_text()
    assert "conditional" not in hlo
    buffer = f"f32[{config.buffer_size},{env.observation_size}]"
    trips = [int(n) for line in hlo.splitlines() if " while(" in line and buffer in line.split(" while(")[0]
             for n in re.findall(r'"known_trip_count":\{"n":"(\d+)"\}', line)]
    assert sorted(n for n in trips if n != config.episode_length) == [2, 4], trips
    # Each step loop stacks its outputs as two int32 rows, the env step's (transition, metrics,
    # gate) and the update's losses (each stacked output costs a dynamic-update-slice per step,
    # a kernel on a GPU; the env step's row does not wait for the update).
    def step_loops(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "scan" and eqn.params["length"] == config.episode_length:
                yield eqn
            for sub in jax.core.jaxprs_in_params(eqn.params):
                yield from step_loops(sub)

    loops = list(step_loops(jax.make_jaxpr(lambda s: fns.run_episodes(s, 6, 0))(state).jaxpr))
    assert len(loops) == 2
    for eqn in loops:
        stacked = eqn.outvars[eqn.params["num_carry"]:]
        assert [v.aval.dtype for v in stacked] == [jnp.int32, jnp.int32]
    # The learning loop's update gate compares `alive` read through a barrier of its own and
    # goes through one itself: XLA fused a plain `alive > 0` with the env's `alive * (1 - done)`
    # (a sibling over their shared operand), which made the update wait for the env step.
    body = loops[1].params["jaxpr"].jaxpr
    barrier_out = {v for e in body.eqns if e.primitive.name == "optimization_barrier" for v in e.outvars}
    barrier_in = {v for e in body.eqns if e.primitive.name == "optimization_barrier" for v in e.invars}
    gate_compares = [e for e in body.eqns if e.primitive.name == "gt" and e.invars[0] in barrier_out]

    def reaches_barrier(v, depth=3):
        users = [e for e in body.eqns if v in e.invars]
        return v in barrier_in or (depth > 0 and any(reaches_barrier(o, depth - 1) for e in users
                                                     if e.primitive.name in ("and", "convert_element_type")
                                                     for o in e.outvars))

    assert any(reaches_barrier(e.outvars[0]) for e in gate_compares), "the gate's `alive > 0` is not behind a barrier"
    with pytest.raises(ValueError, match="start_episode"):
        fns.run_episodes(state, 2, -1)


def test_rows_round_trip_is_exact():
    rows = Rows()
    tree = {"a": jnp.array([1.5, -2.0]), "b": (jnp.int32(2**30 + 1), jnp.array([True, False])),
            "c": jnp.zeros((2, 3)) + jnp.arange(3.0), "d": jnp.float32(np.nan),
            "key": jnp.array([0xFFFFFFFF, 2**31], jnp.uint32)}  # a PRNG key's bits, the sign bit set
    packed = rows.pack(tree)
    assert len(packed) == 1 and packed[0].shape == (14,) and packed[0].dtype == jnp.int32  # one row
    stacked = jax.tree.map(lambda x: jnp.stack([x, x]), packed)  # as a scan stacks them
    back = rows.unpack(stacked)
    chex.assert_trees_all_equal(back, jax.tree.map(lambda x: jnp.stack([x, x]), tree))
    chex.assert_trees_all_equal_dtypes(back, jax.tree.map(lambda x: jnp.stack([x, x]), tree))
    with pytest.raises(TypeError, match="uint8"):
        rows.pack({"x": jnp.zeros(2, jnp.uint8)})


@pytest.mark.slow
def test_env_state_of_other_dtypes_is_carried_as_it_is():
    # The episode loop carries the env state as _Rows' one row where it can; a state with a
    # leaf _Rows does not take (float16 here) runs as before, leaf for leaf, frozen at the end.
    class HalfCounter(PointMass):
        def reset(self, key):
            state = super().reset(key)
            return state.replace(data={**state.data, "half": jnp.zeros((), jnp.float16)})

        def step(self, state, action):
            nxt = super().step(state, action)
            return nxt.replace(data={**nxt.data, "half": state.data["half"] + jnp.float16(1)})

    env = HalfCounter()
    assert Rows.takes(PointMass().reset(jax.random.key(0))) and not Rows.takes(env.reset(jax.random.key(0)))
    config = small_config(num_episodes=3, warmup_episodes=1)
    fns = ddpg.make_train_fns(config, env)
    state, metrics = jax.jit(lambda k: fns.run_episodes(fns.init(k), 3, 0))(jax.random.key(1))
    lengths = np.asarray(metrics["episode_length"])
    assert lengths.shape == (3,) and np.all(lengths >= 1) and int(state.num_updates) > 0
    assert int(state.env_steps) == int(lengths.sum())


@pytest.mark.slow
def test_frozen_leaves_pass_through_the_update_with_fewer_instructions():
    env = PointMass()
    config = SHARED
    default = ddpg.make_networks(config, env.observation_size, env.action_size)

    def labels(params):
        return {"params": {name: jax.tree.map(lambda _: "frozen" if name == "Dense_0" else "train", layer)
                           for name, layer in params["params"].items()}}

    def optimizer(lr):
        return optax.multi_transform({"train": optax.adam(lr), "frozen": optax.set_to_zero()}, labels)

    masked = default.replace(actor_optimizer=optimizer(1e-3), critic_optimizer=optimizer(1e-3))
    frozen = masked.replace(frozen=lambda p: jax.tree.map(lambda label: label == "frozen", labels(p)))
    # A state with a filled buffer (test_chunked_run_equals_uninterrupted's program), as training
    # with the masked optimisers leaves it: their optimiser states, and the frozen layers the same
    # in each network and its target (here every layer, as at the start).
    state, _ = jax.jit(ddpg.make_train(config, env))(jax.random.key(3))
    state = state.replace(actor_opt_state=masked.actor_optimizer.init(state.actor_params),
                          critic_opt_state=masked.critic_optimizer.init(state.critic_params),
                          target_actor_params=state.actor_params, target_critic_params=state.critic_params)
    batch = ddpg.replay_buffer_sample(state.buffer, jax.random.key(4), config.batch_size)
    results, sizes = [], []
    for networks in (masked, frozen):
        update = jax.jit(ddpg.make_update(config, networks))
        results.append(update(state, batch))
        text = update.lower(state, batch).compile().as_text()
        sizes.append(sum(1 for line in text.splitlines() if " = " in line and "parameter(" not in line))
    # The same update, values included, from a smaller program.
    assert_trees_equal(results[0][0].learner(), results[1][0].learner())
    assert sizes[1] < sizes[0], sizes
    bad = masked.replace(frozen=lambda p: jax.tree.map(lambda _: 1, p))
    with pytest.raises(TypeError, match="Python bools"):
        ddpg.make_update(config, bad)(state, batch)
