"""Pure-functional DDPG with an episode buffer and hindsight reward relabelling.

This is Deep Deterministic Policy Gradient (Lillicrap et al., 2016) arranged as
Algorithm 1 of the paper ("DDPG for Arbitration Learning"):

* an outer loop over episodes and an inner loop over the steps of one episode;
* every step acts with ``a_t = clip(mu(s_t) + N_t, -1, 1)``, steps the environment
  and stores the transition in an *episode buffer* ``R_E``;
* once ``warmup_episodes`` (the paper's ``n``) episodes have been collected, every
  step also performs ``updates_per_step`` DDPG updates from the replay buffer ``R``;
* when the episode is over, the rewards of the whole episode are (re)computed in
  hindsight by ``relabel(episode, final_env_state)`` and only then is the episode
  written to ``R``.

Everything is a pure function of explicit pytrees, so ``jax.jit(jax.vmap(train))``
trains many seeds at once, and a hyperparameter sweep over the traced (numeric)
fields of :class:`DDPGConfig` is a ``vmap`` too::

    train = make_train(default_config().replace(num_episodes=100), env)
    final_state, metrics = jax.jit(jax.vmap(train))(jax.random.split(key, 8))

Environment protocol (Brax / MuJoCo Playground style, no auto-reset):
``env.reset(key) -> State``, ``env.step(state, action) -> State``,
``env.observation_size`` and ``env.action_size`` (ints). ``State`` has ``obs``
(``(observation_size,)`` float), ``reward`` and ``done`` (scalars) and ``info``, a
dict with scalar 0/1 entries ``"terminated"`` and ``"truncated"``, plus optionally
``"extras"`` (any pytree, handed to ``relabel``); an optional ``metrics`` dict of
scalars is summed over each episode's steps and reported. Actions live in
``[-1, 1]^action_size``. Truncation bootstraps; only termination zeroes the TD target.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

# The update, the replay buffer and the networks sit in modules beside this one; their names
# are part of the DDPG API.
from arbjax._validate import is_int
from arbjax.agent import step as step_lib
from arbjax.agent.ddpg_config import DDPGConfig, default_config
from arbjax.agent.losses import make_update, optimizers, polyak_update, td_target
from arbjax.agent.networks import MLP, DDPGNetworks, FeedForwardNetwork, FrozenFeatures, make_networks
from arbjax.agent.replay import (
    ReplayBuffer,
    Transition,
    replay_buffer_add,
    replay_buffer_gather,
    replay_buffer_indices,
    replay_buffer_init,
    replay_buffer_sample,
)
from arbjax.agent.rows import AsIs, Rows
from arbjax.agent.types import Environment, Parts, TrainState, as_float, with_learner

__all__ = [
    "MLP", "DDPGConfig", "DDPGNetworks", "Environment", "FeedForwardNetwork", "FrozenFeatures", "ReplayBuffer",
    "TrainFns", "TrainState", "Transition", "default_config", "env_rewards", "make_networks", "make_train",
    "make_train_fns", "make_update", "polyak_update", "replay_buffer_add", "replay_buffer_gather",
    "replay_buffer_indices", "replay_buffer_init", "replay_buffer_sample", "td_target",
]

def env_rewards(episode: Transition, final_env_state: Any) -> jax.Array:
    """The default ``relabel``: keep the environment's own per-step rewards."""
    del final_env_state
    return episode.reward


class TrainFns(NamedTuple):
    """The pure functions built by :func:`make_train_fns`.

    Attributes:
        init: ``init(key) -> TrainState``.
        run_episodes: ``run_episodes(train_state, num_episodes, start_episode=None) ->
            (train_state, metrics)`` with ``num_episodes`` static (``jax.jit(run_episodes,
            static_argnums=1)``, or ``jax.vmap(lambda s: run_episodes(s, k))`` over
            seeds); each metric has leading dimension ``num_episodes``. Chunks
            compose: two calls of ``k`` episodes equal one of ``2 k``, bit for bit.
            ``start_episode`` (static, optional) is the episode count ``train_state`` is
            at (``train_state.episode``; the caller's promise, not checked): given it, the
            chunk runs as two scans, its warm-up episodes' (no update in their steps) and
            the rest's, instead of computing every step's update and masking it away per
            seed; no step tests a predicate (a ``lax.cond`` per step had a GPU's host read
            it every step).
        train: ``train(key) = run_episodes(init(key), config.num_episodes)``.
    """

    init: Callable[[jax.Array], TrainState]
    run_episodes: Callable[[TrainState, int], tuple[TrainState, dict[str, jax.Array]]]
    train: Callable[[jax.Array], tuple[TrainState, dict[str, jax.Array]]]


def init_state(parts: Parts, key: jax.Array) -> TrainState:
    """Algorithm 1's set-up: the networks (or their given initial parameters), their targets,
    the optimisers and an empty replay buffer R."""
    config, env, networks = parts.config, parts.env, parts.networks
    key, key_actor, key_critic = jax.random.split(key, 3)
    actor_params = networks.actor_params
    if actor_params is None:
        actor_params = networks.actor.init(key_actor)
    critic_params = networks.critic_params
    if critic_params is None:
        critic_params = networks.critic.init(key_critic)
    # Shapes only: nothing of the reset runs.
    obs = jax.tree.map(jnp.zeros_like, jax.eval_shape(env.reset, key).obs)
    scalar = jnp.zeros((), jnp.float32)
    example = Transition(obs=obs, action=jnp.zeros((env.action_size,), jnp.float32), reward=scalar, next_obs=obs,
                         terminated=scalar, truncated=scalar, valid=scalar)
    if networks.features is not None:
        feats = jax.tree.map(jnp.zeros_like, jax.eval_shape(
            networks.features.encode, actor_params, critic_params, obs))
        example = example.replace(features=feats, next_features=feats)
    return TrainState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_actor_params=actor_params,
        target_critic_params=critic_params,
        actor_opt_state=parts.actor_opt.init(actor_params),
        critic_opt_state=parts.critic_opt.init(critic_params),
        buffer=replay_buffer_init(example, config.buffer_size),
        key=key,
        episode=jnp.int32(0),
        env_steps=jnp.int32(0),
        num_updates=jnp.int32(0),
    )


def store_episode(parts: Parts, train_state: TrainState, episode: Transition, env_state: Any
                  ) -> tuple[Transition, Any]:
    """Hindsight relabelling (Algorithm 1, after the inner loop): the whole episode buffer R_E
    at once, then into R: (the stored transitions, the new buffer). Extras are dropped from R:
    the update never reads them and they would multiply its memory."""
    horizon, networks = parts.config.episode_length, parts.networks
    rewards = parts.relabel(episode, env_state)
    if jnp.shape(rewards) != (horizon,):
        raise ValueError(f"relabel must return shape ({horizon},), got {jnp.shape(rewards)}")
    stored = episode.replace(reward=as_float(rewards), extras={})
    if networks.features is not None:  # the frozen features, once per stored transition
        encode = networks.features.encode
        stored = stored.replace(
            features=encode(train_state.actor_params, train_state.critic_params, episode.obs),
            next_features=encode(train_state.actor_params, train_state.critic_params, episode.next_obs))
    return stored, replay_buffer_add(train_state.buffer, stored)


def episode_metrics(config: DDPGConfig, episode: Transition, stored: Transition, env_metrics: dict,
                    gate: jax.Array, update_metrics: dict) -> dict[str, jax.Array]:
    """An episode's metrics (`make_train`'s list) from its steps' rows."""
    valid = episode.valid > 0
    length = jnp.sum(valid, dtype=jnp.int32)
    update_steps = jnp.sum(gate, dtype=jnp.int32)
    per_update = jnp.maximum(update_steps, 1)

    def valid_sum(x: jax.Array) -> jax.Array:
        mask = valid.reshape(valid.shape + (1,) * (x.ndim - 1))
        return jnp.sum(jnp.where(mask, x, 0.0), axis=0)

    return {
        "episode_return": valid_sum(episode.reward),
        "relabelled_return": valid_sum(stored.reward),
        "episode_length": length,
        "terminated": valid_sum(episode.terminated),
        "num_updates": update_steps * config.updates_per_step,
        "critic_loss": jnp.sum(jnp.where(gate, update_metrics["critic_loss"], 0.0)) / per_update,
        "actor_loss": jnp.sum(jnp.where(gate, update_metrics["actor_loss"], 0.0)) / per_update,
        "q_mean": jnp.sum(jnp.where(gate, update_metrics["q_mean"], 0.0)) / per_update,
        **{f"env/{name}": valid_sum(as_float(value)) for name, value in env_metrics.items()},
    }


def run_episode(parts: Parts, train_state: TrainState, episode_index: jax.Array | None,
                learning: bool | None = None) -> tuple[TrainState, dict[str, jax.Array]]:
    """One episode of Algorithm 1: reset, the inner loop of steps (`step.make_env_step`), then
    the episode relabelled into R (`store_episode`)."""
    config, env = parts.config, parts.env
    horizon = config.episode_length
    key, key_reset, key_batches = jax.random.split(train_state.key, 3)
    env_state = env.reset(key_reset)
    alive = 1.0 - as_float(env_state.done)
    rows, update_rows = Rows(), Rows()
    env_rows = Rows() if Rows.takes((env_state, alive)) else AsIs()
    env_step = step_lib.make_env_step(parts, episode_index, learning, env_rows)

    def step_in_rows(carry, xs):
        # The step's outputs stacked as rows, not ~20 leaves; the update's losses in a row of
        # their own, so that writing the env step's row does not wait for the update.
        carry, (transition, env_metrics, gate, update_metrics) = env_step(carry, xs)
        return carry, (rows.pack((transition, env_metrics, gate)), update_rows.pack(update_metrics))

    # The replay buffer does not change during the episode (R_E joins R after it), so the
    # minibatches of all its updates are drawn here at once, and no step's update waits
    # on drawing its own (a chain of small kernels on a GPU's critical path).
    batch_index = replay_buffer_indices(
        train_state.buffer, key_batches, (horizon, config.updates_per_step, config.batch_size))
    learner = train_state.learner()
    (train_state, learner, env_packed), stacked = jax.lax.scan(
        step_in_rows,
        (train_state.replace(key=key), learner, env_rows.pack((env_state, alive))),
        (jnp.arange(horizon), batch_index),
        unroll=config.unroll,
    )
    env_state, _ = env_rows.unpack(env_packed)
    episode, env_metrics, gate = rows.unpack(stacked[0])
    update_metrics = update_rows.unpack(stacked[1])
    train_state = with_learner(train_state, learner)
    stored, buffer = store_episode(parts, train_state, episode, env_state)
    metrics = episode_metrics(config, episode, stored, env_metrics, gate, update_metrics)
    train_state = train_state.replace(
        buffer=buffer,
        episode=train_state.episode + 1,
        env_steps=train_state.env_steps + metrics["episode_length"],
    )
    return train_state, metrics


def run_episodes(parts: Parts, train_state: TrainState, num_episodes: int, start_episode: int | None = None
                 ) -> tuple[TrainState, dict[str, jax.Array]]:
    """Algorithm 1's outer loop over `num_episodes` episodes (`TrainFns.run_episodes`)."""
    if start_episode is None:
        return jax.lax.scan(lambda ts, ep: run_episode(parts, ts, ep), train_state, None, length=num_episodes)
    if not is_int(start_episode) or start_episode < 0:
        raise ValueError(f"start_episode={start_episode!r} is invalid: must be an integer >= 0 (or None)")
    # The chunk's warm-up episodes (no update) and the rest, each its own scan.
    warm = min(max(parts.config.warmup_episodes - start_episode, 0), num_episodes)
    outputs = []
    for first, count, learning in ((start_episode, warm, False),
                                   (start_episode + warm, num_episodes - warm, True)):
        if count or (learning and not outputs):  # (an empty chunk: one empty scan)
            train_state, metrics = jax.lax.scan(
                lambda ts, ep, learning=learning: run_episode(parts, ts, ep, learning), train_state,
                jnp.arange(first, first + count, dtype=jnp.int32))
            outputs.append(metrics)
    return train_state, jax.tree.map(lambda *m: jnp.concatenate(m), *outputs)


def make_train_fns(
    config: DDPGConfig,
    env: Environment,
    relabel: Callable[[Transition, Any], jax.Array] | None = None,
    networks: DDPGNetworks | None = None,
) -> TrainFns:
    """Builds ``init``, ``run_episodes`` and ``train`` (Algorithm 1 of the paper).

    ``config.validate()`` runs here, before anything is traced.

    Args:
        config: Hyperparameters.
        env: An environment following the module's protocol; it must not auto-reset.
        relabel: ``relabel(episode, final_env_state) -> rewards (T,)``, called once
            per episode on the whole episode buffer (leaves ``(T, ...)``, with
            ``episode.reward`` the env's rewards and ``episode.extras`` the env's
            ``info["extras"]`` returned by each step) and the env state the episode
            ended in. Rows with ``valid == 0`` are ignored. Default: the env rewards.
        networks: Actor/critic and optional initial params/optimisers; default
            :func:`make_networks`.

    Returns:
        A :class:`TrainFns`. Every function is pure and ``jit``/``vmap``-able.
    """
    config.validate()
    relabel = env_rewards if relabel is None else relabel
    networks = make_networks(config, env.observation_size, env.action_size) if networks is None else networks
    actor_opt, critic_opt = optimizers(config, networks)
    parts = Parts(config, env, relabel, networks, actor_opt, critic_opt, make_update(config, networks))

    def init(key: jax.Array) -> TrainState:
        return init_state(parts, key)

    def run(train_state: TrainState, num_episodes: int, start_episode: int | None = None):
        return run_episodes(parts, train_state, num_episodes, start_episode)

    def train(key: jax.Array) -> tuple[TrainState, dict[str, jax.Array]]:
        return run(init(key), config.num_episodes, 0)

    return TrainFns(init=init, run_episodes=run, train=train)


def make_train(
    config: DDPGConfig,
    env: Environment,
    relabel: Callable[[Transition, Any], jax.Array] | None = None,
    networks: DDPGNetworks | None = None,
) -> Callable[[jax.Array], tuple[TrainState, dict[str, jax.Array]]]:
    """Builds ``train(key) -> (final_state, metrics)``; see :func:`make_train_fns`.

    Metrics are stacked over episodes (leading dimension ``num_episodes``):
    ``episode_return`` (env rewards), ``relabelled_return`` (what went into the
    replay buffer), ``episode_length``, ``terminated``, ``num_updates``, the means
    over the episode's updates of ``critic_loss``, ``actor_loss`` and ``q_mean``
    (0 without updates), and ``env/<name>`` for each entry of the env's ``metrics``,
    summed over the episode's valid steps.
    """
    return make_train_fns(config, env, relabel=relabel, networks=networks).train
