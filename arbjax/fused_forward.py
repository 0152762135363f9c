"""Small MLPs' forward passes as one Pallas (Triton) kernel each: acting's networks on a GPU.

Every environment step on a GPU runs a chain of dependent kernels, and the networks acting
evaluates are a link of it per dense layer: XLA writes a layer of a few rows (one observation
per seed for the actor, the goals and the user's query for the sub-policy) as a reduction, one
kernel, so the paper's actor (its frozen head and the trainable layers after it) is ~6 kernels
and the sub-policy 4 on the critical path. Here a whole net is one ``pallas_call``: the rows
padded to blocks of 16, each block one program (under ``vmap``, one per block and seed), the
layers one after the other in registers, products in full float32 (``Precision.HIGHEST``: the
values of XLA's reductions up to summation order, where a tensor-core product would round the
inputs to TF32).

A net is a chain of :class:`Stage`\\ s, each a flat matrix of dense layers in
:mod:`arbjax.fused_update`'s layout (``_NetLayout``; the learner's actor matrix is one) with an
activation after each layer; a stage may add the net's input's first ``skip`` columns to its
output at column ``skip_at`` (the paper's ``[head(s \\ a^H), a^H]``: :func:`head_stage`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax
from jax.experimental import pallas as pl

from arbjax import fused_update as fu

ROWS = 16  # rows per program: Triton's smallest product tile
ACTIVATIONS = ("relu", "gelu", "tanh", "none")


@struct.dataclass
class Stage:
    """Dense layers in one flat matrix, an activation after each.

    Attributes:
        matrix: ``(layout.height, layout.width)`` float32 (or batched: leading axes under
            ``vmap``), the layers' padded kernels and bias rows (``fused_update._NetLayout``).
        layout: Where each layer lies in ``matrix`` (static).
        activations: One of :data:`ACTIVATIONS` per layer (static).
        skip, skip_at: After the last layer, the net input's first ``skip`` columns are added
            to columns ``[skip_at, skip_at + skip)`` of the output (static; 0: none).
    """

    matrix: jax.Array
    layout: Any = struct.field(pytree_node=False)
    activations: tuple[str, ...] = struct.field(pytree_node=False)
    skip: int = struct.field(pytree_node=False, default=0)
    skip_at: int = struct.field(pytree_node=False, default=0)

    @property
    def in_width(self) -> int:
        return self.layout.entries[0].cols if self.layout.entries[0].transposed else self.layout.entries[0].rows

    @property
    def out_width(self) -> int:  # the last entry is the last layer's bias row
        return self.layout.entries[-1].cols


def _check_activations(activations: Sequence[str], layers: int) -> tuple[str, ...]:
    activations = tuple(activations)
    bad = [a for a in activations if a not in ACTIVATIONS]
    if bad or len(activations) != layers:
        raise ValueError(f"fused forward: activations {activations!r} must be {layers} of {ACTIVATIONS}")
    return activations


def stage(params: Any, layers: Sequence[str], activations: Sequence[str], in_offset: int = 0,
          skip: int = 0, skip_at: int = 0) -> Stage:
    """The named dense layers of a Flax parameter dict (``params["params"][name]``) as a stage.

    ``in_offset``: the first layer reads the input's columns from ``in_offset`` on (its
    kernel is stored after ``in_offset`` zero rows, so the stage takes the whole input).
    """
    layers = tuple(layers)
    activations = _check_activations(activations, len(layers))
    if in_offset < 0 or skip < 0 or skip_at < 0:
        raise ValueError(f"fused forward: in_offset={in_offset}, skip={skip}, skip_at={skip_at} must be >= 0")
    if not layers:
        raise ValueError("fused forward: a stage needs at least one layer")
    inner = {}
    for name in layers:
        for what in ("kernel", "bias"):
            try:
                params["params"][name][what]
            except (KeyError, TypeError) as err:
                raise ValueError(f"fused forward: no params['params'][{name!r}][{what!r}]") from err
        inner[name] = dict(params["params"][name])
    if in_offset:
        k = inner[layers[0]]["kernel"]
        inner[layers[0]]["kernel"] = jnp.concatenate([jnp.zeros((in_offset, k.shape[1]), k.dtype), k])
    tree = {"params": inner}
    layout = fu._net_layout(tree, layers, None)
    out = int(jnp.shape(inner[layers[-1]]["kernel"])[1])
    if skip and skip_at < out:
        raise ValueError(f"fused forward: skip_at={skip_at} overlaps the last layer's {out} outputs")
    if skip and fu.width(skip_at + skip) > layout.entries[-1].cols:
        raise ValueError(f"fused forward: skip columns [{skip_at}, {skip_at + skip}) beyond the output's padded "
                         f"width {layout.entries[-1].cols}")
    return Stage(matrix=fu._pack_flat(tree, layout, layers, None), layout=layout, activations=activations,
                 skip=skip, skip_at=skip_at)


def head_stage(head_params: Any, layers: Sequence[str], skip: int) -> Stage:
    """The paper's frozen head as a stage: ``[MLP(x[skip:]), x[:skip]]`` with ReLU between the
    layers and none after the last (:func:`arbjax.arbitration.head_features`, ``skip=2``)."""
    layers = tuple(layers)
    out = int(jnp.shape(head_params["params"][layers[-1]]["kernel"])[1])
    return stage(head_params, layers, ("relu",) * (len(layers) - 1) + ("none",), in_offset=skip,
                 skip=skip, skip_at=out)


def _activate(z: jax.Array, name: str) -> jax.Array:
    if name == "relu":
        return jnp.maximum(z, 0.0)
    if name == "gelu":  # jax.nn.gelu(approximate=True), flax's nn.gelu
        return z * (0.5 * (1.0 + jnp.tanh(0.7978845608028654 * (z + 0.044715 * (z * z * z)))))
    if name == "tanh":
        return jnp.tanh(z)
    return z


PRECISIONS = {"highest": lax.Precision.HIGHEST, "default": lax.Precision.DEFAULT}  # float32 / TF32 products


def _dot(a, b, transposed: bool, precision):
    dims = (((1,), (1,)) if transposed else ((1,), (0,)), ((), ()))
    return lax.dot_general(a, b, dims, precision=precision, preferred_element_type=jnp.float32)


def _columns_moved(x: jax.Array, count: int, at: int, width: int) -> jax.Array:
    """x's first ``count`` columns at columns ``[at, at + count)`` of a ``width``-wide zero
    tensor, as a product with a 0/1 matrix (exact at HIGHEST precision)."""
    shape = (x.shape[1], width)
    i, j = lax.broadcasted_iota(jnp.int32, shape, 0), lax.broadcasted_iota(jnp.int32, shape, 1)
    move = jnp.where((i < count) & (j == i + at), 1.0, 0.0)
    return _dot(x, move, False, lax.Precision.HIGHEST)


def _run_stages(stages: Sequence[Stage], x: jax.Array, nets: Sequence[list[jax.Array]],
                precision=lax.Precision.HIGHEST) -> jax.Array:
    h = x
    for st, net in zip(stages, nets, strict=True):
        for i, act in enumerate(st.activations):
            w, b = net[2 * i], net[2 * i + 1]
            h = _activate(_dot(h, w, st.layout.entries[2 * i].transposed, precision) + b, act)
        if st.skip:
            h = h + _columns_moved(x, st.skip, st.skip_at, h.shape[1])
    return h


def _stages_in_kernel(stages: tuple[Stage, ...], precision, reload: bool, x_ref, net_refs) -> jax.Array:
    nets = [fu._load_flat(r, st.layout, reload) for r, st in zip(net_refs, stages, strict=True)]
    return _run_stages(stages, x_ref[...], nets, precision)


def _kernel(stages: tuple[Stage, ...], precision, reload: bool, x_ref, *refs):
    *net_refs, o_ref = refs
    o_ref[...] = _stages_in_kernel(stages, precision, reload, x_ref, net_refs)


def _explore_kernel(stages: tuple[Stage, ...], action_size: int, x_ref, noise_ref, *refs):
    """:func:`_kernel` on one observation (row 0 of the block), then ``clip(mu + noise, -1, 1)``
    stored as ``(action_size,)``: each entry of row 0 picked by a masked sum (Triton slices no
    register tensor), so that the output needs no slice of XLA's after the kernel."""
    *net_refs, o_ref = refs
    h = _stages_in_kernel(stages, PRECISIONS["highest"], True, x_ref, net_refs)
    row, col = lax.broadcasted_iota(jnp.int32, h.shape, 0), lax.broadcasted_iota(jnp.int32, h.shape, 1)
    for j in range(action_size):  # (the output's padding entries, if any, are not written)
        mu = jnp.sum(jnp.where((row == 0) & (col == j), h, 0.0))
        o_ref[j] = jnp.clip(mu + noise_ref[j], -1.0, 1.0)


def _check_chain(stages: Sequence[Stage], n_in: int) -> None:
    if not stages:
        raise ValueError("fused forward: no stages")
    if fu.width(n_in) != stages[0].in_width:
        raise ValueError(f"fused forward: the input has {n_in} columns, the first stage reads {stages[0].in_width} "
                         f"(padded)")
    for a, b in zip(stages, stages[1:], strict=False):
        if a.out_width != b.in_width:
            raise ValueError(f"fused forward: a stage gives {a.out_width} columns (padded), the next reads "
                             f"{b.in_width}")


def _checked_padded(stages: tuple[Stage, ...], xp: jax.Array, out_size: int, size_name: str,
                    one_block: bool) -> jax.Array:
    """``xp`` as float32 where it is a padded input of ``stages`` (``one_block``: exactly one block
    of rows) and they give ``out_size`` columns (``size_name``: that argument's name); else raises
    ValueError naming what is wrong."""
    xp = jnp.asarray(xp, jnp.float32)
    width = stages[0].in_width
    rows_ok = xp.ndim == 2 and (xp.shape[0] == ROWS if one_block else xp.shape[0] % ROWS == 0)
    if not rows_ok or xp.shape[1] != width:
        what = f"one observation carried padded is ({ROWS}, {width})" if one_block else \
            f"a padded input is (a multiple of {ROWS} rows, {width})"
        raise ValueError(f"fused forward: {what}, got {xp.shape}")
    _check_chain(stages, xp.shape[-1])
    if out_size > stages[-1].out_width:
        raise ValueError(f"fused forward: {size_name}={out_size} beyond the last stage's {stages[-1].out_width} "
                         f"columns")
    return xp


def pad_input(stages: Sequence[Stage], x: jax.Array) -> jax.Array:
    """``x`` (``(..., n)``) as :func:`forward_padded` reads it: its rows (the leading axes,
    flattened) padded with zero rows to a multiple of :data:`ROWS` (at least one block), its
    columns with zeros to the first stage's padded width."""
    stages = tuple(stages)
    x = jnp.asarray(x, jnp.float32)
    _check_chain(stages, x.shape[-1])
    rows = math.prod(int(d) for d in x.shape[:-1])
    padded_rows = max(ROWS, -(-rows // ROWS) * ROWS)
    return fu._pad(x.reshape(rows, x.shape[-1]), (padded_rows, stages[0].in_width))


def forward(stages: Sequence[Stage], x: jax.Array, out_size: int, *, num_warps: int = 4,
            precision: str = "highest", reload_weights: bool = True, interpret: bool = False) -> jax.Array:
    """The chain of ``stages`` on ``x`` (``(..., n)``): ``(..., out_size)``, one kernel.

    The rows (``x``'s leading axes, flattened) are padded to blocks of :data:`ROWS`, each block
    a program; a stage's matrix with leading axes under ``vmap`` gives one grid axis more.
    ``precision``: the layers' products, ``"highest"`` (float32) or ``"default"`` (TF32 on a
    GPU's tensor cores). ``reload_weights``: each weight read where its product uses it
    (``False``: all at the kernel's start; :attr:`arbjax.fused_update.FusedMLP.reload_weights`).
    ``interpret``: Pallas' interpreter (any platform; for tests).
    """
    lead = jnp.shape(x)[:-1]
    out = forward_padded(stages, pad_input(stages, x), out_size, num_warps=num_warps, precision=precision,
                         reload_weights=reload_weights, interpret=interpret)
    rows = math.prod(int(d) for d in lead)
    return out[:rows].reshape(lead + (out_size,))


def forward_padded(stages: Sequence[Stage], xp: jax.Array, out_size: int, *, num_warps: int = 4,
                   precision: str = "highest", reload_weights: bool = True, interpret: bool = False) -> jax.Array:
    """:func:`forward` on an input :func:`pad_input` padded: ``(padded rows, out_size)``, the
    padding rows' outputs included (a caller that carries its input padded, e.g. acting's
    observation through a training loop, spares the padding's kernel on every call)."""
    if precision not in PRECISIONS:
        raise ValueError(f"fused forward: precision={precision!r} must be one of {tuple(PRECISIONS)}")
    stages = tuple(stages)
    xp = _checked_padded(stages, xp, out_size, "out_size", one_block=False)
    padded_rows = xp.shape[0]
    width_out = stages[-1].out_width
    out = pl.pallas_call(
        lambda *refs: _kernel(stages, PRECISIONS[precision], reload_weights, *refs), grid=(padded_rows // ROWS,), name="mlp_forward",
        in_specs=[pl.BlockSpec((ROWS, xp.shape[1]), lambda i: (i, 0))]
        + [pl.BlockSpec(st.matrix.shape, lambda i: (0, 0)) for st in stages],
        out_specs=pl.BlockSpec((ROWS, width_out), lambda i: (i, 0)),
        out_shape=jax.ShapeDtypeStruct((padded_rows, width_out), jnp.float32),
        interpret=interpret, **fu.compiler_params(num_warps, interpret))(xp, *(st.matrix for st in stages))
    return out[:, :out_size]


def reference(stages: Sequence[Stage], x: jax.Array, out_size: int) -> jax.Array:
    """:func:`forward` in XLA's ops on the same matrices (for tests and other platforms)."""
    stages = tuple(stages)
    x = jnp.asarray(x, jnp.float32)
    _check_chain(stages, x.shape[-1])
    flat = x.reshape(-1, x.shape[-1])
    xp = fu._pad(flat, (flat.shape[0], stages[0].in_width))
    nets = [[st.matrix[e.row:e.row + e.rows, :e.cols] for e in st.layout.entries] for st in stages]
    return _run_stages(stages, xp, nets)[:, :out_size].reshape(x.shape[:-1] + (out_size,))


# ------------------------------------------------------------------ acting's actor (DDPG)
ACTOR_WARPS = 4


def acts_in_kernel(spec: fu.FusedMLP, cached_features: bool) -> bool:
    """Whether acting's actor is one kernel for networks with this spec (``FusedMLP.acting``)."""
    return spec.acting and spec.rows_per_program is not None and (not cached_features or spec.acting_head is not None)


def pack_head(spec: fu.FusedMLP, actor_params: Any, obs_size: int) -> Stage | None:
    """The spec's ``acting_head`` of ``actor_params`` as a stage (``None`` without one); raises
    ValueError where the head does not read ``obs_size - skip`` entries or does not give what
    the actor's first trainable layer reads."""
    head = spec.acting_head
    if head is None:
        return None
    try:
        params = {"params": actor_params["params"][head.path]}
        kernels = [jnp.shape(params["params"][name]["kernel"]) for name in head.layers]
    except (KeyError, TypeError) as err:
        raise ValueError(f"FusedMLP.acting_head: no layers {head.layers} under actor_params['params'][{head.path!r}]"
                         ) from err
    if not 0 <= head.skip < obs_size or kernels[0][0] != obs_size - head.skip:
        raise ValueError(f"FusedMLP.acting_head: its first layer reads {kernels[0][0]} entries, the observation "
                         f"has {obs_size} of which it skips {head.skip}")
    reads = jnp.shape(fu._layer(actor_params, spec.actor_layers[0], "kernel"))[0]
    if kernels[-1][1] + head.skip != reads:
        raise ValueError(f"FusedMLP.acting_head: gives {kernels[-1][1]} + {head.skip} features, the actor's layer "
                         f"{spec.actor_layers[0]!r} reads {reads}")
    return head_stage(params, head.layers, head.skip)


def _acting_stages(spec: fu.FusedMLP, packed: fu.PackedLearner) -> list[Stage]:
    if packed.layout is None:
        raise ValueError("fused forward: acting's kernel needs the row-parallel layout (FusedMLP.rows_per_program)")
    n = len(spec.actor_layers)
    actor = Stage(matrix=packed.actor[0], layout=packed.layout[0], activations=("relu",) * (n - 1) + ("tanh",))
    return [actor] if packed.acting_head is None else [packed.acting_head, actor]


def act(spec: fu.FusedMLP, packed: fu.PackedLearner, obs: jax.Array, action_size: int,
        interpret: bool = False, xla_ops: bool = False) -> jax.Array:
    """The actor's action on ``obs`` from the learner's flat matrix (``rows_per_program``'s
    layout), through the packed head where there is one: one kernel (``xla_ops``: the same as
    XLA's ops, :func:`reference`)."""
    stages = _acting_stages(spec, packed)
    if xla_ops:
        return reference(stages, obs, action_size)
    return forward(stages, obs, action_size, num_warps=ACTOR_WARPS, interpret=interpret)


def act_input(spec: fu.FusedMLP, packed: fu.PackedLearner, obs: jax.Array) -> jax.Array:
    """One observation ``obs`` (``(n,)``) as :func:`act_padded` reads it (:func:`pad_input`)."""
    return pad_input(_acting_stages(spec, packed), obs)


def act_padded(spec: fu.FusedMLP, packed: fu.PackedLearner, padded_obs: jax.Array, action_size: int,
               interpret: bool = False, xla_ops: bool = False) -> jax.Array:
    """:func:`act` of one observation carried as :func:`act_input` gives it: ``(action_size,)``."""
    stages = _acting_stages(spec, packed)
    if xla_ops:
        return reference(stages, padded_obs, action_size)[0]
    return forward_padded(stages, padded_obs, action_size, num_warps=ACTOR_WARPS, interpret=interpret)[0]


def explore_padded(spec: fu.FusedMLP, packed: fu.PackedLearner, padded_obs: jax.Array, noise: jax.Array,
                   action_size: int, interpret: bool = False, xla_ops: bool = False) -> jax.Array:
    """The exploring action ``clip(mu + noise, -1, 1)`` of one observation carried as
    :func:`act_input` gives it, ``mu`` :func:`act_padded`'s: ``(action_size,)``, one kernel.

    The noise's add and the clip in acting's kernel, its output the action itself: with
    ``act_padded`` they were a kernel of XLA's between the actor's and the env step's (the arm's,
    ``BaxterReach.step_unit``) on the training step's critical chain. ``noise``: ``(action_size,)``.
    ``xla_ops``: the same with XLA's ops (:func:`reference`).
    """
    stages = tuple(_acting_stages(spec, packed))
    noise = jnp.asarray(noise, jnp.float32)
    if noise.shape != (action_size,):
        raise ValueError(f"fused forward: noise of shape {noise.shape}, expected ({action_size},)")
    if xla_ops:
        return jnp.clip(reference(stages, padded_obs, action_size)[0] + noise, -1.0, 1.0)
    xp = _checked_padded(stages, padded_obs, action_size, "action_size", one_block=True)
    # Triton's blocks are powers of two: the noise and the output padded to one (no pad or slice
    # kernel for the arbitration task's two actions).
    width = 1 << (action_size - 1).bit_length()
    out = pl.pallas_call(
        lambda *refs: _explore_kernel(stages, action_size, *refs), grid=(1,), name="mlp_explore",
        in_specs=[pl.BlockSpec(xp.shape, lambda i: (0, 0)), pl.BlockSpec((width,), lambda i: (0,))]
        + [pl.BlockSpec(st.matrix.shape, lambda i: (0, 0)) for st in stages],
        out_specs=pl.BlockSpec((width,), lambda i: (0,)),
        out_shape=jax.ShapeDtypeStruct((width,), jnp.float32),
        interpret=interpret, **fu.compiler_params(ACTOR_WARPS, interpret))(
            xp, fu._pad(noise, (width,)), *(st.matrix for st in stages))
    return out[:action_size]
