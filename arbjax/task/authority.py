"""The robot's authority over the arbitrated action, and the target authorities pretraining aims at.

An authority w in [0, 1] mixes the human's action with the predicted sub-policy's,

    a^S = w a^R_pred + (1 - w) a^H,        a^R_pred = a^R_{argmax b},

so w = 0 is Direct control and w = 1 full robot authority, exactly. Linear blending (Dragan &
Srinivasa) is w = alpha, the prediction's confidence alpha = clip((b_max - 1/G) / (1 - 1/G), 0, 1).

Pretraining targets (`TARGETS`, what the actor imitates before DDPG refines it):
- "robot": w = 1, full robot authority (the paper's pretraining, Sec. IV-F);
- "blend": w = alpha, Linear blending;
- "lead": w = alpha + (1 - alpha) lead(s), where lead is 1 while every sub-policy points within
  `lead_angle` degrees of every other and falls linearly to 0 at twice that angle. Where the
  sub-policies agree, as beside the obstacle or at the start, the predicted goal does not matter:
  every goal's sub-policy goes the same way, and the robot can lead whatever the goal, which is
  what keeps the Straight user off the obstacle. Where they disagree, a decision point, the
  authority is blending's confidence.
- "steady": w = lead + (1 - lead) (sigma + (1 - sigma) alpha^2), sigma = clip(1 - u / `steady_scale`,
  0, 1), with u the user's unsteadiness (`arbjax.task.state`; s_t must hold it). Outside the
  lead, a steady user (u near 0: a user who misperceives the goal, or drives straight at it)
  gets the robot's full authority, which corrects a steady error; an unsteady one (u at or past
  `steady_scale`) gets alpha^2, less than blending's alpha, since its own command averaged over
  steps already heads for its goal and a confident but wrong prediction is what costs it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from arbjax.task import state as s_t

TARGETS = ("robot", "blend", "lead", "steady")


@dataclasses.dataclass(frozen=True)
class Rule:
    """A target authority (`target_authority`'s arguments but the state's): what a residual actor
    (`--actor-output residual`) refines, w = clip(w*(s) + bound tanh(z), 0, 1)."""

    target: str = "lead"
    lead_angle: float = 30.0
    steady_scale: float = 0.35
    bound: float = 0.2

    def authority(self, sub: jax.Array, scores: jax.Array, unsteadiness: jax.Array | None = None) -> jax.Array:
        return target_authority(sub, scores, self.target, self.lead_angle, unsteadiness, self.steady_scale)

    def refine(self, base: jax.Array, z: jax.Array) -> jax.Array:
        """w = clip(base + bound tanh(z), 0, 1): within `bound` of the rule's authority."""
        return jnp.clip(base + self.bound * jnp.tanh(z), 0.0, 1.0)


def blend_weight(scores: jax.Array) -> jax.Array:
    """Linear blending's authority alpha over the last axis of the G scores b: (..., G) -> (...)."""
    g = scores.shape[-1]
    return jnp.clip((jnp.max(scores, -1) - 1.0 / g) / (1.0 - 1.0 / g), 0.0, 1.0)


def predicted(sub: jax.Array, scores: jax.Array) -> jax.Array:
    """a^R_pred, the highest-score goal's sub-policy action: (..., G, 2), (..., G) -> (..., 2)."""
    idx = jnp.argmax(scores, -1)
    return jnp.take_along_axis(sub, idx[..., None, None], axis=-2)[..., 0, :]


def authority_action(w: jax.Array, user_action: jax.Array, sub: jax.Array, scores: jax.Array) -> jax.Array:
    """a^S = w a^R_pred + (1 - w) a^H for an authority w (..., 1) in [0, 1]."""
    return w * predicted(sub, scores) + (1.0 - w) * user_action


def hindsight_action(user_action: jax.Array, sub: jax.Array, scores: jax.Array) -> jax.Array:
    """Shared autonomy toward every goal at once, after Javdani, Srinivasa & Bagnell's hindsight
    optimisation: the belief-weighted sum of every goal's sub-policy action, sum_g b_g a^R_g,
    blended with a^H by the prediction's confidence alpha (`blend_weight`). With a one-hot belief
    it is Linear blending toward that goal."""
    b = scores / jnp.maximum(jnp.sum(scores, -1, keepdims=True), 1e-12)
    assist = jnp.einsum("...g,...gi->...i", b, sub)
    alpha = blend_weight(scores)[..., None]
    return alpha * assist + (1.0 - alpha) * user_action


def spread_degrees(sub: jax.Array, min_norm: float = 1e-6) -> jax.Array:
    """The largest angle (degrees) between two sub-policies' directions: (..., G, 2) -> (...)."""
    u = sub / jnp.maximum(jnp.linalg.norm(sub, axis=-1, keepdims=True), min_norm)
    cos = jnp.einsum("...gi,...hi->...gh", u, u)
    return jnp.degrees(jnp.arccos(jnp.clip(jnp.min(cos, (-2, -1)), -1.0, 1.0)))


def lead_share(sub: jax.Array, lead_angle: float) -> jax.Array:
    """1 where the sub-policies' spread is within `lead_angle` degrees, 0 past twice that, linear
    between: (..., G, 2) -> (...)."""
    return jnp.clip(2.0 - spread_degrees(sub) / lead_angle, 0.0, 1.0)


def steady_share(unsteadiness: jax.Array, steady_scale: float) -> jax.Array:
    """sigma = clip(1 - u / steady_scale, 0, 1): 1 for a steady user, 0 from `steady_scale` on."""
    return jnp.clip(1.0 - unsteadiness / steady_scale, 0.0, 1.0)


def target_authority(sub: jax.Array, scores: jax.Array, target: str, lead_angle: float = 30.0,
                     unsteadiness: jax.Array | None = None, steady_scale: float = 0.35) -> jax.Array:
    """The authority w (...) of pretraining target `target` (`TARGETS`) for sub-policy actions
    (..., G, 2), scores (..., G) and, for "steady", the user's unsteadiness (...)."""
    if target not in TARGETS:
        raise ValueError(f"target={target!r}: choose from {TARGETS}")
    if target == "robot":
        return jnp.ones(scores.shape[:-1], scores.dtype)
    alpha = blend_weight(scores)
    if target == "blend":
        return alpha
    lead = lead_share(sub, lead_angle)
    if target == "lead":
        return alpha + (1.0 - alpha) * lead
    if unsteadiness is None:
        raise ValueError("target 'steady' reads the user's unsteadiness: s_t must hold it")
    sigma = steady_share(unsteadiness, steady_scale)
    return lead + (1.0 - lead) * (sigma + (1.0 - sigma) * jnp.square(alpha))


def split_state(obs_vec: jax.Array, num_goals: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(a^H (..., 2), a^R (..., G, 2), b (..., G)) read off s_t (`arbjax.task.state`)."""
    parts = s_t.unpack(obs_vec, num_goals)
    return parts.user_action, parts.sub_actions, parts.scores


def target_action(obs_vec: jax.Array, num_goals: int, target: str, lead_angle: float = 30.0,
                  steady_scale: float = 0.35) -> jax.Array:
    """The action a^S of pretraining target `target` at s_t (..., obs) -> (..., 2)."""
    parts = s_t.unpack(obs_vec, num_goals)
    a_h, sub, b = parts.user_action, parts.sub_actions, parts.scores
    u = parts.unsteadiness[..., 0] if parts.unsteadiness.shape[-1] else None
    w = target_authority(sub, b, target, lead_angle, u, steady_scale)[..., None]
    return authority_action(w, a_h, sub, b)
