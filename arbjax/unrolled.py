"""Reductions over a short, static last axis (a 2-D velocity, a few goals) as unrolled
elementwise ops.

On a GPU XLA makes every reduction a kernel of its own: it fuses the elementwise ops that feed
a reduction into it, but a reduction's result feeding another reduction starts a new kernel.
The step of the training loop is a chain of such small reductions (a norm to clip the action,
the user's unit vectors, the intent filter's distances and normaliser), each a dependent
kernel launch of a few microseconds for a sum of two or three numbers. Written here as
``x[..., 0] + x[..., 1] + ...`` they are elementwise ops that fuse with their neighbours.

Only on CUDA GPUs: elsewhere each function is the ``jnp``/``jax.nn`` reduction itself
(``lax.platform_dependent``), so a CPU program, and the CPU's training runs and their tested
learning curves, are what they were bit for bit. On a GPU the values are those of the
reductions up to rounding: a sum runs in index order from the first element, and
``softmax``/``logsumexp`` subtract the maximum the way ``jax.nn`` does. Gradients are those of
the same expressions. Use them for axes of a handful of elements; for long axes the reduction
is the better program.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

MAX_UNROLLED = 16  # longer (or empty) axes take the jnp reduction on every platform


def _unrollable(shape: tuple[int, ...]) -> bool:
    """Whether a last axis is short enough to unroll (ValueError for a scalar)."""
    if not shape:
        raise ValueError("unrolled reductions need at least one axis, got a scalar")
    return 1 <= shape[-1] <= MAX_UNROLLED


def _columns(x: jax.typing.ArrayLike) -> list[jax.Array]:
    x = jnp.asarray(x)
    if not _unrollable(x.shape):
        raise ValueError(f"unrolled reductions take a last axis of 1..{MAX_UNROLLED} elements, got {x.shape[-1]}")
    return [x[..., i] for i in range(x.shape[-1])]


def _keep(y: jax.Array, keepdims: bool) -> jax.Array:
    return y[..., None] if keepdims else y


def _sum(x: jax.typing.ArrayLike, keepdims: bool = False) -> jax.Array:
    """``jnp.sum(x, axis=-1, keepdims=keepdims)``, added in index order."""
    return _keep(functools.reduce(jnp.add, _columns(x)), keepdims)


def _max(x: jax.typing.ArrayLike, keepdims: bool = False) -> jax.Array:
    """``jnp.max(x, axis=-1, keepdims=keepdims)`` (NaN if any element is NaN)."""
    return _keep(functools.reduce(jnp.maximum, _columns(x)), keepdims)


def _min(x: jax.typing.ArrayLike, keepdims: bool = False) -> jax.Array:
    """``jnp.min(x, axis=-1, keepdims=keepdims)`` (NaN if any element is NaN)."""
    return _keep(functools.reduce(jnp.minimum, _columns(x)), keepdims)


def _all(x: jax.typing.ArrayLike) -> jax.Array:
    """``jnp.all(x, axis=-1)`` of a boolean array."""
    return functools.reduce(jnp.logical_and, _columns(jnp.asarray(x, bool)))


def _argmax(x: jax.typing.ArrayLike) -> jax.Array:
    """``jnp.argmax(x, axis=-1)`` as int32: the first index of the largest value, a NaN's index
    counting as the largest (the first NaN's)."""
    columns = _columns(x)
    best, index = columns[0], jnp.zeros(columns[0].shape, jnp.int32)
    for i, c in enumerate(columns[1:], start=1):
        # Take c where it is larger, or NaN where the best so far is not.
        take = (c > best) | (jnp.isnan(c) & ~jnp.isnan(best))
        best, index = jnp.where(take, c, best), jnp.where(take, jnp.int32(i), index)
    return index


def _norm(x: jax.typing.ArrayLike, keepdims: bool = False) -> jax.Array:
    """``jnp.linalg.norm(x, axis=-1, keepdims=keepdims)``: the square root of the sum of squares
    (no overflow guard: for velocities and positions of a table-top scene)."""
    x = jnp.asarray(x)
    return jnp.sqrt(_sum(x * x, keepdims))


def _logsumexp(x: jax.typing.ArrayLike) -> jax.Array:
    """``jax.nn.logsumexp(x, axis=-1)``: the maximum subtracted (a non-finite maximum as 0, with
    no gradient through it), then log of the sum of exponentials."""
    x = jnp.asarray(x)
    top = _max(x, keepdims=True)
    top = jax.lax.stop_gradient(jnp.where(jnp.isfinite(top), top, jnp.zeros_like(top)))
    return jnp.log(_sum(jnp.exp(x - top))) + top[..., 0]


def _softmax(x: jax.typing.ArrayLike) -> jax.Array:
    """``jax.nn.softmax(x, axis=-1)``: exp(x - max) over its sum."""
    x = jnp.asarray(x)
    e = jnp.exp(x - jax.lax.stop_gradient(_max(x, keepdims=True)))
    return e / _sum(e, keepdims=True)


def _on_cuda(unrolled_fn, reference_fn, x, *args):
    if not _unrollable(jnp.shape(x)):  # (e.g. a scene of many goals): the reduction itself
        return reference_fn(jnp.asarray(x), *args)
    return jax.lax.platform_dependent(
        jnp.asarray(x), cuda=lambda x: unrolled_fn(x, *args), default=lambda x: reference_fn(x, *args))


def sum_last(x: jax.typing.ArrayLike, keepdims: bool = False) -> jax.Array:
    """``jnp.sum(x, axis=-1, keepdims=keepdims)``; on CUDA added in index order."""
    return _on_cuda(_sum, lambda x, k: jnp.sum(x, axis=-1, keepdims=k), x, keepdims)


def max_last(x: jax.typing.ArrayLike, keepdims: bool = False) -> jax.Array:
    """``jnp.max(x, axis=-1, keepdims=keepdims)`` (NaN if any element is NaN)."""
    return _on_cuda(_max, lambda x, k: jnp.max(x, axis=-1, keepdims=k), x, keepdims)


def min_last(x: jax.typing.ArrayLike, keepdims: bool = False) -> jax.Array:
    """``jnp.min(x, axis=-1, keepdims=keepdims)`` (NaN if any element is NaN)."""
    return _on_cuda(_min, lambda x, k: jnp.min(x, axis=-1, keepdims=k), x, keepdims)


def all_last(x: jax.typing.ArrayLike) -> jax.Array:
    """``jnp.all(x, axis=-1)`` of a boolean array."""
    return _on_cuda(_all, lambda x: jnp.all(x, axis=-1), jnp.asarray(x, bool))


def argmax_last(x: jax.typing.ArrayLike) -> jax.Array:
    """``jnp.argmax(x, axis=-1)`` as int32: the first index of the largest value, a NaN's index
    counting as the largest (the first NaN's)."""
    return _on_cuda(_argmax, lambda x: jnp.argmax(x, axis=-1).astype(jnp.int32), x)


def norm_last(x: jax.typing.ArrayLike, keepdims: bool = False) -> jax.Array:
    """``jnp.linalg.norm(x, axis=-1, keepdims=keepdims)``; on CUDA the square root of the sum of
    squares (no overflow guard: for velocities and positions of a table-top scene)."""
    return _on_cuda(_norm, lambda x, k: jnp.linalg.norm(x, axis=-1, keepdims=k), x, keepdims)


def logsumexp_last(x: jax.typing.ArrayLike) -> jax.Array:
    """``jax.nn.logsumexp(x, axis=-1)``; on CUDA the maximum subtracted (a non-finite maximum as
    0, with no gradient through it), then the log of the sum of exponentials."""
    return _on_cuda(_logsumexp, lambda x: jax.nn.logsumexp(x, axis=-1), x)


def softmax_last(x: jax.typing.ArrayLike) -> jax.Array:
    """``jax.nn.softmax(x, axis=-1)``; on CUDA exp(x - max) over its sum."""
    return _on_cuda(_softmax, lambda x: jax.nn.softmax(x, axis=-1), x)
