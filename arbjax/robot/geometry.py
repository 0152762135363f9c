"""Closed-form distances between segments, for capsule-against-obstacle collision checks."""

from __future__ import annotations

import jax
import jax.numpy as jnp

_EPS = 1e-9


def segment_segment_distance(p1: jax.Array, q1: jax.Array, p2: jax.Array, q2: jax.Array) -> jax.Array:
    """Smallest distance between segments [p1, q1] and [p2, q2] in 3-D (branch-free).

    The closest-point parameters of the two infinite lines are clamped to [0, 1] in the order
    of Ericson, *Real-Time Collision Detection*, Sec. 5.1.9; degenerate (zero-length) segments
    reduce to point-segment distances. Broadcasts over leading axes.

    Args:
      p1, q1: (..., 3) endpoints of the first segment.
      p2, q2: (..., 3) endpoints of the second segment.

    Returns:
      (...,) distances.
    """
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    s, t = closest_parameters(jnp.sum(d1 * d1, -1), jnp.sum(d1 * d2, -1), jnp.sum(d1 * r, -1),
                              jnp.sum(d2 * d2, -1), jnp.sum(d2 * r, -1))
    delta = (p1 + d1 * s[..., None]) - (p2 + d2 * t[..., None])
    return jnp.sqrt(jnp.sum(delta * delta, -1) + 1e-18)


def closest_parameters(a, b, c, e, f):
    """(s, t) in [0, 1]: where on segments p1 + s d1 and p2 + t d2 their closest points lie,
    from a = d1.d1, b = d1.d2, c = d1.r, e = d2.d2, f = d2.r with r = p1 - p2 (elementwise)."""
    denom = a * e - b * b
    # s on the first segment for the closest points of the lines (0 for parallel lines).
    s = jnp.where(denom > _EPS * jnp.maximum(a * e, _EPS), (b * f - c * e) / jnp.maximum(denom, _EPS), 0.0)
    # A point-like second segment: s is the projection of p2 on the first segment.
    s = jnp.where(e > _EPS, s, -c / jnp.maximum(a, _EPS))
    s = jnp.where(a > _EPS, jnp.clip(s, 0.0, 1.0), 0.0)
    t = jnp.where(e > _EPS, (b * s + f) / jnp.maximum(e, _EPS), 0.0)
    # If t left [0, 1], clamp it and recompute s for the clamped t.
    t_clamped = jnp.clip(t, 0.0, 1.0)
    s = jnp.where((t != t_clamped) & (a > _EPS), jnp.clip((t_clamped * b - c) / jnp.maximum(a, _EPS), 0.0, 1.0), s)
    return s, t_clamped


def point_segment_distance(x: jax.Array, p: jax.Array, q: jax.Array) -> jax.Array:
    """Distance from points x (..., D) to segments [p, q] (..., D)."""
    d = q - p
    t = jnp.clip(jnp.sum((x - p) * d, -1) / jnp.maximum(jnp.sum(d * d, -1), _EPS), 0.0, 1.0)
    delta = x - (p + d * t[..., None])
    return jnp.sqrt(jnp.sum(delta * delta, -1) + 1e-18)
