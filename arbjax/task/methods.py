"""The assistance methods that Table 1 compares, as actions: a^S from s_t, a^H and the actor's.

- `combined`, `env`: the learned arbitration agents of the two reward variants (Alg. 1, 2);
- `direct`: Direct control, a^S = a^H;
- `blend`: linear policy blending after Dragan & Srinivasa, a^S = alpha a^R_pred + (1 - alpha)
  a^H, with alpha = (b_max - 1/G) / (1 - 1/G), the prediction's confidence. The paper does not
  run it; it is the baseline a learned arbitration should beat;
- `hindsight`: shared autonomy after Javdani, Srinivasa & Bagnell's hindsight optimisation,
  which assists toward every goal at once, weighted by the belief, instead of toward the most
  likely one: a^S = alpha sum_g b_g a^R_g + (1 - alpha) a^H (`authority.hindsight_action`).

Shared by the evaluation (`arbjax.evaluate`) and the teleoperation page (`arbjax.teleop`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from arbjax.task import arbitration, authority
from arbjax.task import state as s_t

METHODS = ("combined", "env", "direct", "blend", "hindsight")
LEARNED = ("combined", "env")  # the methods that need a trained actor, in METHODS' order
METHOD_LABELS = {"combined": "Combined reward", "env": "Environment reward", "direct": "Direct control",
                 "blend": "Linear blending", "hindsight": "Hindsight optimisation"}


def blend_action(obs_vec: jax.Array, user_action: jax.Array, num_goals: int) -> jax.Array:
    """Dragan & Srinivasa linear blending toward the most likely goal's sub-policy."""
    scores = s_t.unpack(obs_vec, num_goals).scores
    alpha = authority.blend_weight(scores)
    return alpha * arbitration.predicted_action(obs_vec, num_goals) + (1.0 - alpha) * user_action


def hindsight_action(obs_vec: jax.Array, user_action: jax.Array, num_goals: int) -> jax.Array:
    """Javdani et al.'s assistance toward every goal, weighted by the scores, blended with a^H."""
    _, sub, scores = authority.split_state(obs_vec, num_goals)
    return authority.hindsight_action(user_action, sub, scores)


def method_action(method: jax.Array, learned: jax.Array, obs_vec: jax.Array, user_action: jax.Array,
                  num_goals: int) -> jax.Array:
    """a^S of assistance method `method` (an index into `METHODS`, may be traced): the learned
    actor's action for the two learned methods, a^H for Direct control, linear blending, or
    hindsight optimisation."""
    blend = blend_action(obs_vec, user_action, num_goals)
    hindsight = hindsight_action(obs_vec, user_action, num_goals)
    return jnp.where(method < 2, learned, jnp.where(method == 2, user_action,
                                                    jnp.where(method == 3, blend, hindsight)))
