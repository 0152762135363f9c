"""A pytree of small arrays carried or stacked by a `lax.scan` as one int32 row.

A scan stacks each output leaf with its own dynamic-update-slice per iteration (on a GPU, a
kernel each: ~20 for a DDPG step's transition, metrics and gate), and a carried pytree costs a
select and a loop-carry copy per leaf; one row makes each of those one op.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

_ROW_DTYPES = (jnp.float32, jnp.int32, jnp.uint32, jnp.bool_)  # what `Rows` packs


class Rows:
    """A pytree of small arrays as one int32 row (float32 and uint32 leaves bitcast, int32 and
    bool leaves as they are), and back, bit for bit."""

    def __init__(self) -> None:
        self.spec = None  # (treedef, [(offset, shape, dtype)]), set by `pack`

    def pack(self, tree: Any) -> tuple[jax.Array]:
        leaves, treedef = jax.tree.flatten(tree)
        parts, spec, size = [], [], 0
        for leaf in leaves:
            leaf = jnp.asarray(leaf)
            if leaf.dtype not in _ROW_DTYPES:
                raise TypeError(f"Rows: leaf dtype {leaf.dtype} is not float32, int32, uint32 or bool")
            spec.append((size, leaf.shape, leaf.dtype))
            size += leaf.size
            flat = leaf.reshape(-1)
            if leaf.dtype in (jnp.float32, jnp.uint32):  # the same bits
                flat = jax.lax.bitcast_convert_type(flat, jnp.int32)
            parts.append(flat.astype(jnp.int32))
        self.spec = (treedef, spec)
        return (jnp.concatenate(parts) if parts else jnp.zeros((0,), jnp.int32),)

    def unpack(self, rows: tuple[jax.Array]) -> Any:
        """The tree of `pack`'s last call, from the row with leading axes (e.g. a scan's (T,))."""
        treedef, spec = self.spec
        row = rows[0]
        lead = row.shape[:-1]
        leaves = [self._leaf(row[..., o:o + math.prod(shape)].reshape(lead + shape), dtype)
                  for o, shape, dtype in spec]
        return jax.tree.unflatten(treedef, leaves)

    @staticmethod
    def _leaf(x: jax.Array, dtype) -> jax.Array:
        if dtype in (jnp.float32, jnp.uint32):
            return jax.lax.bitcast_convert_type(x, dtype)
        return x.astype(dtype)

    @staticmethod
    def takes(tree: Any) -> bool:
        """Whether every leaf has a dtype `pack` takes (float32, int32, uint32, bool)."""
        return all(jnp.asarray(x).dtype in _ROW_DTYPES for x in jax.tree.leaves(tree))


class AsIs:
    """`Rows`' interface that keeps a pytree as it is (for leaves of other dtypes)."""

    @staticmethod
    def pack(tree: Any) -> Any:
        return tree

    @staticmethod
    def unpack(tree: Any) -> Any:
        return tree
