"""Probe environments with known answers for testing learners (rejax style).

Both follow the protocol of :mod:`arbjax.ddpg`: ``reset(key) -> State``,
``step(state, action) -> State``, ``observation_size``, ``action_size``; terminated
and truncated kept apart in ``info``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class State:
    """Environment state (Brax / MuJoCo Playground convention)."""

    data: dict[str, jax.Array]
    obs: jax.Array  # (observation_size,) float32
    reward: jax.Array  # () float32
    done: jax.Array  # () float32
    metrics: dict[str, jax.Array]  # () float32 each
    info: dict[str, Any]  # terminated, truncated, extras


class Bandit:
    """A one-step continuous bandit with reward ``-||a - a*||^2``.

    The observation is constant and every episode terminates after one step, so
    ``Q*(s, a) = -||a - a*||^2``: the optimal action is ``a*`` and ``Q*(s, a*) = 0``.
    """

    observation_size = 1

    def __init__(self, optimum: tuple[float, ...] = (0.4, -0.2)):
        self.optimum = jnp.asarray(optimum, jnp.float32)
        self.action_size = len(optimum)

    def reset(self, key: jax.Array) -> State:
        del key
        zero = jnp.zeros((), jnp.float32)
        return State(
            data={},
            obs=jnp.ones((1,), jnp.float32),
            reward=zero,
            done=zero,
            metrics={},
            info={"terminated": zero, "truncated": zero},
        )

    def step(self, state: State, action: jax.Array) -> State:
        one = jnp.ones((), jnp.float32)
        reward = -jnp.sum(jnp.square(action - self.optimum))
        return state.replace(reward=reward, done=one, info={**state.info, "terminated": one})


class PointMass:
    """A 2-D point that must reach a goal.

    Observation ``(x, y, goal_x, goal_y)``; action = velocity in ``[-1, 1]^2`` moving the
    point by ``speed * action`` per step inside ``[-1, 1]^2``. Reward is minus the
    distance to the goal after the step; the episode terminates once the distance is
    below ``goal_radius`` and is truncated after ``max_steps`` steps. Start and goal
    are uniform in the square, so any start can reach the goal in at most
    ``ceil((2 * sqrt(2) - goal_radius) / speed) = 19`` steps with the defaults.
    ``info["extras"]["goal"]`` holds the goal, ``metrics["reached"]`` the success.
    """

    observation_size = 4
    action_size = 2

    def __init__(self, max_steps: int = 30, speed: float = 0.15, goal_radius: float = 0.1):
        self.max_steps = max_steps
        self.speed = speed
        self.goal_radius = goal_radius

    def reset(self, key: jax.Array) -> State:
        key_pos, key_goal = jax.random.split(key)
        pos = jax.random.uniform(key_pos, (2,), jnp.float32, -1.0, 1.0)
        goal = jax.random.uniform(key_goal, (2,), jnp.float32, -1.0, 1.0)
        zero = jnp.zeros((), jnp.float32)
        return State(
            data={"pos": pos, "goal": goal, "step": jnp.zeros((), jnp.int32)},
            obs=jnp.concatenate([pos, goal]),
            reward=zero,
            done=zero,
            metrics={"reached": zero, "distance": zero},
            info={"terminated": zero, "truncated": zero, "extras": {"goal": goal}},
        )

    def step(self, state: State, action: jax.Array) -> State:
        goal = state.data["goal"]
        pos = jnp.clip(state.data["pos"] + self.speed * action, -1.0, 1.0)
        step = state.data["step"] + 1
        distance = jnp.linalg.norm(pos - goal)
        terminated = (distance < self.goal_radius).astype(jnp.float32)
        truncated = (1.0 - terminated) * (step >= self.max_steps).astype(jnp.float32)
        return state.replace(
            data={"pos": pos, "goal": goal, "step": step},
            obs=jnp.concatenate([pos, goal]),
            reward=-distance,
            done=jnp.maximum(terminated, truncated),
            metrics={"reached": terminated, "distance": distance},
            info={**state.info, "terminated": terminated, "truncated": truncated},
        )
