"""The command conventions every actor's output goes through before the arm moves: a command
is a planar velocity in units of the top speed, non-finite entries 0, norm clipped to 1."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def clip_norm(action: jax.typing.ArrayLike, max_norm: jax.typing.ArrayLike) -> jax.Array:
    """Scale `action` down to norm `max_norm` if it is longer: a * min(1, max_norm / ||a||).

    Args:
        action: (..., 2) velocities.
        max_norm: the largest norm allowed.

    Returns:
        The clipped action; zero stays zero, with finite gradients.
    """
    action = jnp.asarray(action)
    sq = jnp.sum(jnp.square(action), axis=-1, keepdims=True)
    over = sq > jnp.square(max_norm)
    scale = jnp.where(over, max_norm * jax.lax.rsqrt(jnp.where(over, sq, 1.0)), 1.0)
    return action * scale


def unit_command(action: jax.typing.ArrayLike) -> jax.Array:
    """A normalised command as the arbitration env executes it: non-finite entries 0, then the
    norm clipped to 1 (:func:`clip_norm`)."""
    action = jnp.asarray(action)
    return clip_norm(jnp.where(jnp.isfinite(action), action, 0.0), 1.0)
