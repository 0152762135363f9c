"""One step of Algorithm 1's inner loop: act with exploration noise, step the environment, keep
the transition in the episode buffer R_E, and (once `warmup_episodes` episodes are in R) run
the step's DDPG updates. `arbjax.ddpg.run_episode` scans it over an episode."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from arbjax.agent.replay import Transition, replay_buffer_gather
from arbjax.agent.rows import AsIs, Rows
from arbjax.agent.types import Params, Parts, TrainState, as_float, with_learner

NO_UPDATE_METRICS = ("critic_loss", "actor_loss", "q_mean")


def learn(parts: Parts, train_state: TrainState, learner: tuple, index: jax.Array,
          actor_gate: jax.Array) -> tuple[tuple, dict[str, jax.Array]]:
    """The step's `updates_per_step` DDPG updates of the learner fields, from the buffer slots
    `index` (updates_per_step, batch_size), drawn before the episode."""
    def one_update(ts: TrainState, rows: jax.Array) -> tuple[TrainState, dict]:
        return parts.update(ts, replay_buffer_gather(ts.buffer, rows), actor_gate)

    updated, metrics = jax.lax.scan(one_update, with_learner(train_state, learner), index)
    return updated.learner(), jax.tree.map(jnp.mean, metrics)


def act_with(parts: Parts, params: Params, obs: jax.Array) -> jax.Array:
    """mu(obs). Acting reads the actor's parameters through an optimisation barrier: otherwise
    XLA may fuse the actor's last layer with the update's Adam step of the same leaves (a
    multi-output fusion over their shared operand), which makes the action, and the whole env
    step after it, wait for the update's gradients. With the barrier the two stay independent,
    for a GPU to overlap."""
    return parts.networks.actor.apply(*jax.lax.optimization_barrier((params, obs)))


def explore(parts: Parts, learner: tuple, obs: Any, noise: jax.Array) -> jax.Array:
    """a_t = clip(mu(s_t) + N_t, -1, 1), mu the actor of the learner fields."""
    return jnp.clip(act_with(parts, learner[0], obs) + noise, -1.0, 1.0)


def draw_noise(parts: Parts, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A step's exploration noise N_t: (the key after the step, the noise)."""
    key, key_noise = jax.random.split(key)
    return key, parts.config.exploration_noise * jax.random.normal(key_noise, (parts.env.action_size,), jnp.float32)


def transition_of(env_state: Any, action: jax.Array, next_state: Any, alive: jax.Array, last: jax.Array
                  ) -> Transition:
    """The step's transition for R_E; the end of the inner loop (`last`) is a time limit too,
    so it counts as truncation."""
    terminated = as_float(next_state.info["terminated"])
    cut = (1.0 - terminated) * as_float(last)
    return Transition(
        obs=env_state.obs,
        action=action,
        reward=as_float(next_state.reward),
        next_obs=next_state.obs,
        terminated=terminated,
        truncated=jnp.maximum(as_float(next_state.info["truncated"]), cut),
        valid=alive,
        extras=next_state.info.get("extras", {}),
    )


def gated_update(parts: Parts, train_state: TrainState, learner: tuple, valid: jax.Array,
                 batch_index: jax.Array, episode: jax.Array | None, learning: bool | None):
    """The step's updates where Algorithm 1 makes them: on every real step once `n` episodes
    are in R. Returns (learner fields, update metrics, gate).

    Where the gate is per seed (`learning is None`: it comes from the traced, vmapped
    `train_state.episode`) a `lax.cond` would run both branches under `vmap` anyway, so the
    update is always computed and kept with `jnp.where` on the learner fields only (O(params),
    never O(buffer)); the compute wasted is that of the warm-up episodes and of the masked
    steps after an episode's end. Where the caller knows the episode (`run_episodes`'
    `start_episode`), whether it learns is a Python bool (`learning`): a warm-up episode's
    steps hold no update at all, and no step tests a predicate (which on a GPU has the host
    read it every step).
    """
    config = parts.config
    count = train_state.episode if episode is None else episode
    learns = count >= config.warmup_episodes if learning is None else learning
    actor_gate = count >= config.warmup_episodes + config.actor_delay_episodes
    # Through barriers: where the learner's gate selects read `alive` themselves, XLA may fuse
    # them with the new `alive` (a sibling over their shared operand), or it merges `alive > 0`
    # with `alive * (1 - done)` into one multi-output fusion; either way the update, which does
    # not depend on this step's env step, would wait for it.
    valid = jax.lax.optimization_barrier(valid)
    gate = jax.lax.optimization_barrier(learns & (valid > 0))
    if learning is False:
        zero = jnp.zeros((), jnp.float32)
        return learner, {name: zero for name in NO_UPDATE_METRICS}, gate
    new, update_metrics = learn(parts, train_state, learner, batch_index, actor_gate)
    return jax.tree.map(lambda n, o: jnp.where(gate, n, o), new, learner), update_metrics, gate


def make_env_step(parts: Parts, episode: jax.Array | None, learning: bool | None, env_rows: Rows | AsIs):
    """The inner loop's body, `env_step((train_state, learner, env_packed), (t, batch_index))`."""
    horizon = parts.config.episode_length

    def env_step(carry: tuple, xs: tuple[jax.Array, jax.Array]) -> tuple[tuple, tuple]:
        # The learner fields live in `learner` during the episode; those of `train_state` are
        # the episode's first and are not read until `with_learner`. The env state and `alive`
        # are carried as `env_rows`' one row, frozen with one select (an env state with leaves
        # of other dtypes, typed PRNG keys, float16, ..., is carried as it is).
        train_state, learner, env_packed = carry
        env_state, alive = env_rows.unpack(env_packed)
        t, batch_index = xs
        key, noise = draw_noise(parts, train_state.key)
        train_state = train_state.replace(key=key)
        action = explore(parts, learner, env_state.obs, noise)
        next_state = parts.env.step(env_state, action)
        transition = transition_of(env_state, action, next_state, alive, t == horizon - 1)
        env_metrics = getattr(next_state, "metrics", None) or {}
        # Once the episode is over the env state is frozen (steps of a finished episode may
        # return anything; `where`, unlike a multiply, drops NaNs).
        alive_next = alive * (1.0 - as_float(next_state.done))  # (0 where `alive` is)
        env_packed = jax.tree.map(lambda n, o: jnp.where(alive > 0, n, o),
                                  env_rows.pack((next_state, alive_next)), env_packed)
        learner, update_metrics, gate = gated_update(parts, train_state, learner, transition.valid, batch_index,
                                                     episode, learning)
        train_state = train_state.replace(
            num_updates=train_state.num_updates + gate.astype(jnp.int32) * parts.config.updates_per_step)
        return (train_state, learner, env_packed), (transition, env_metrics, gate, update_metrics)

    return env_step
