"""Reductions over a short, static last axis (a 2-D velocity, a few goals) as unrolled
elementwise ops.

On a GPU XLA makes every reduction a kernel of its own: it fuses the elementwise ops that feed
a reduction into it, but a reduction's result feeding another reduction starts a new kernel.
The step of the training loop is a chain of such small reductions (a norm to clip the action,
the user's unit vectors, the intent filter's distances and normaliser), each a dependent
kernel launch of a few microseconds for a sum of two or three numbers. Written here as
``x[..., 0] + x[..., 1] + ...`` they are elementwise ops that fuse with their neighbours.

The values are those of the ``jnp`` reductions they replace: a sum runs in index order from
the first element, which is XLA's order for these lengths (``(0 + x0) + x1 == x0 + x1``), and
``softmax``/``logsumexp`` subtract the maximum the way ``jax.nn`` does. Gradients are those of
the same expressions. Use them for axes of a handful of elements; for long axes the
``jnp`` reduction is the better program.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

MAX_UNROLLED = 16  # longer axes are a programming error here: use the jnp reduction


def _columns(x: jax.typing.ArrayLike) -> list[jax.Array]:
    x = jnp.asarray(x)
    if x.ndim == 0:
        raise ValueError("unrolled reductions need at least one axis, got a scalar")
    n = x.shape[-1]
    if not 1 <= n <= MAX_UNROLLED:
        raise ValueError(f"unrolled reductions take a last axis of 1..{MAX_UNROLLED} elements, got {n}")
    return [x[..., i] for i in range(n)]


def _keep(y: jax.Array, keepdims: bool) -> jax.Array:
    return y[..., None] if keepdims else y


def sum_last(x: jax.typing.ArrayLike, keepdims: bool = False) -> jax.Array:
    """``jnp.sum(x, axis=-1, keepdims=keepdims)``, added in index order."""
    return _keep(functools.reduce(jnp.add, _columns(x)), keepdims)


def max_last(x: jax.typing.ArrayLike, keepdims: bool = False) -> jax.Array:
    """``jnp.max(x, axis=-1, keepdims=keepdims)`` (NaN if any element is NaN)."""
    return _keep(functools.reduce(jnp.maximum, _columns(x)), keepdims)


def min_last(x: jax.typing.ArrayLike, keepdims: bool = False) -> jax.Array:
    """``jnp.min(x, axis=-1, keepdims=keepdims)`` (NaN if any element is NaN)."""
    return _keep(functools.reduce(jnp.minimum, _columns(x)), keepdims)


def all_last(x: jax.typing.ArrayLike) -> jax.Array:
    """``jnp.all(x, axis=-1)`` of a boolean array."""
    return functools.reduce(jnp.logical_and, _columns(jnp.asarray(x, bool)))


def argmax_last(x: jax.typing.ArrayLike) -> jax.Array:
    """``jnp.argmax(x, axis=-1)`` as int32: the first index of the largest value, a NaN's index
    counting as the largest (the first NaN's)."""
    columns = _columns(x)
    best, index = columns[0], jnp.zeros(columns[0].shape, jnp.int32)
    for i, c in enumerate(columns[1:], start=1):
        # Take c where it is larger, or NaN where the best so far is not.
        take = (c > best) | (jnp.isnan(c) & ~jnp.isnan(best))
        best, index = jnp.where(take, c, best), jnp.where(take, jnp.int32(i), index)
    return index


def norm_last(x: jax.typing.ArrayLike, keepdims: bool = False) -> jax.Array:
    """``jnp.linalg.norm(x, axis=-1, keepdims=keepdims)``: the square root of the sum of squares
    (no overflow guard: for velocities and positions of a table-top scene)."""
    x = jnp.asarray(x)
    return jnp.sqrt(sum_last(x * x, keepdims))


def logsumexp_last(x: jax.typing.ArrayLike) -> jax.Array:
    """``jax.nn.logsumexp(x, axis=-1)``: the maximum subtracted (a non-finite maximum as 0, with
    no gradient through it), then log of the sum of exponentials."""
    x = jnp.asarray(x)
    top = max_last(x, keepdims=True)
    top = jax.lax.stop_gradient(jnp.where(jnp.isfinite(top), top, jnp.zeros_like(top)))
    return jnp.log(sum_last(jnp.exp(x - top))) + top[..., 0]


def softmax_last(x: jax.typing.ArrayLike) -> jax.Array:
    """``jax.nn.softmax(x, axis=-1)``: exp(x - max) over its sum."""
    x = jnp.asarray(x)
    e = jnp.exp(x - jax.lax.stop_gradient(max_last(x, keepdims=True)))
    return e / sum_last(e, keepdims=True)
