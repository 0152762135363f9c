"""s_t, the arbitration agent's state (Sec. IV-F), and its parts: `pack` lays it out, `unpack`
reads it back; nothing else indexes into s_t.

Layout, for G goals: [a^H (2), a^R_1..G (2G), b_1..G (G), gripper (2), goal distances (G),
obstacle distance (1)] = (17,) for G = 3. Positions are in the workspace frame (centred,
divided by half its side) and distances divided by half the side, so every entry is O(1).

Beyond the paper, s_t can end with one more entry (`memory`): the user's unsteadiness u_t, an
exponential moving average of how far each fresh command a^H_t moves from the last one,

    u_t = lam u_{t-1} + (1 - lam) ||a^H_t - a^H_{t-1}||   where a^H_t != a^H_{t-1}, else u_{t-1},

u_0 = 0, in units of the top speed (so u in [0, 2]). A noisy operator's command jumps from step
to step and a steady one's does not; a command equal to the last one (a stale command, or a
stop) carries no news of either, so it leaves u as it is. `next_unsteadiness` is the update.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp

USER = 2  # a^H's entries, first in s_t


class Parts(NamedTuple):
    """s_t's parts, each with s_t's leading axes."""

    user_action: jax.Array  # (..., 2) a^H
    sub_actions: jax.Array  # (..., G, 2) a^R_g, the sub-policies' actions toward each goal
    scores: jax.Array  # (..., G) b_g, the intent prediction
    gripper: jax.Array  # (..., 2)
    goal_dist: jax.Array  # (..., G)
    obstacle_dist: jax.Array  # (..., 1)
    unsteadiness: jax.Array  # (..., 1) u_t where s_t has it (`memory`), else (..., 0)


def size(num_goals: int, memory: bool = False) -> int:
    """s_t's length for `num_goals` goals, with the unsteadiness entry if `memory`."""
    return USER + 2 * num_goals + num_goals + 2 + num_goals + 1 + int(memory)


def pack(user_action, sub_actions, scores, obs, env_config, unsteadiness=None) -> jax.Array:
    """s_t from a^H, the sub-policies' actions (G, 2), the scores (G,) and the env's observation;
    with u_t last where `unsteadiness` is given."""
    scale = 0.5 * env_config.workspace_size
    centre = jnp.asarray(env_config.workspace_center, jnp.float32)
    return jnp.concatenate([
        user_action,
        jnp.ravel(sub_actions),
        scores,
        (obs.gripper_pos - centre) / scale,
        obs.goal_dist / scale,
        jnp.reshape(obs.obstacle_dist, (1,)) / scale,
    ] + ([] if unsteadiness is None else [jnp.reshape(unsteadiness, (1,)).astype(jnp.float32)]))


def unpack(s: jax.Array, num_goals: int) -> Parts:
    """s_t's parts (`Parts`), for any leading axes; s_t with or without the unsteadiness."""
    g, lead = num_goals, s.shape[:-1]
    ends = list(itertools.accumulate([USER, 2 * g, g, 2, g, 1]))
    if s.shape[-1] not in (ends[-1], ends[-1] + 1):
        raise ValueError(f"s_t of length {s.shape[-1]}: {ends[-1]} or {ends[-1] + 1} for {g} goals")
    a, sub, b, grip, dist, obst = (s[..., lo:hi] for lo, hi in zip([0] + ends[:-1], ends))
    return Parts(a, sub.reshape(lead + (g, 2)), b, grip, dist, obst, s[..., ends[-1]:])


def next_unsteadiness(unsteadiness: jax.Array, previous: jax.Array, user_action: jax.Array,
                      memory: float) -> jax.Array:
    """u_t from u_{t-1}, a^H_{t-1} and a^H_t (normalised) with memory lam = `memory` (the
    module's docstring): unchanged where the command repeats the last one exactly."""
    fresh = jnp.any(user_action != previous, axis=-1)
    step = jnp.linalg.norm(user_action - previous, axis=-1)
    return jnp.where(fresh, memory * unsteadiness + (1.0 - memory) * step, unsteadiness)


def without_user(s: jax.Array) -> jax.Array:
    """s_t less a^H: what the frozen head reads."""
    return s[..., USER:]
