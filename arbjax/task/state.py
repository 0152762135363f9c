"""s_t, the arbitration agent's state (Sec. IV-F), and its parts: `pack` lays it out, `unpack`
reads it back; nothing else indexes into s_t.

Layout, for G goals: [a^H (2), a^R_1..G (2G), b_1..G (G), gripper (2), goal distances (G),
obstacle distance (1)] = (17,) for G = 3. Positions are in the workspace frame (centred,
divided by half its side) and distances divided by half the side, so every entry is O(1).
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


def size(num_goals: int) -> int:
    """s_t's length for `num_goals` goals."""
    return USER + 2 * num_goals + num_goals + 2 + num_goals + 1


def pack(user_action, sub_actions, scores, obs, env_config) -> jax.Array:
    """s_t from a^H, the sub-policies' actions (G, 2), the scores (G,) and the env's observation."""
    scale = 0.5 * env_config.workspace_size
    centre = jnp.asarray(env_config.workspace_center, jnp.float32)
    return jnp.concatenate([
        user_action,
        jnp.ravel(sub_actions),
        scores,
        (obs.gripper_pos - centre) / scale,
        obs.goal_dist / scale,
        jnp.reshape(obs.obstacle_dist, (1,)) / scale,
    ])


def unpack(s: jax.Array, num_goals: int) -> Parts:
    """s_t's parts (`Parts`), for any leading axes."""
    g, lead = num_goals, s.shape[:-1]
    ends = list(itertools.accumulate([USER, 2 * g, g, 2, g, 1]))
    a, sub, b, grip, dist, obst = (s[..., lo:hi] for lo, hi in zip([0] + ends[:-1], ends))
    return Parts(a, sub.reshape(lead + (g, 2)), b, grip, dist, obst)


def without_user(s: jax.Array) -> jax.Array:
    """s_t less a^H: what the frozen head reads."""
    return s[..., USER:]
