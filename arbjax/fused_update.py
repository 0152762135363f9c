"""The DDPG update as Pallas (Triton) kernels on a GPU.

On a GPU the sequential training loop is bound by kernel count, not arithmetic: XLA runs one
update of the paper's small networks as a chain of ~57 kernels (3-4 per dense layer and
direction, a fusion per Adam step), ~1 us each, every environment step. This module runs the
update - TD target from the target networks, critic loss and its gradient, the critic's Adam
step, the actor's loss on the updated critic and its gradient, the actor's Adam step, both
Polyak averages - in a few kernels, two ways:

* row-parallel (``FusedMLP.rows_per_program``, the networks' default spec): a kernel of
  ``batch / rows_per_program`` programs per seed, each the critic's gradient on its rows of the
  minibatch; XLA's sum over the programs, Adam step and Polyak average on the critic's one flat
  matrix (:class:`_NetLayout`, a fusion); a second kernel, the actor's gradient through the
  updated critic, row block by row block; XLA's step for the actor (two kernels and two
  fusions an update). On one H100 (12 seeds, ``benchmarks/RESULTS.md`` session 7) the training
  step with them and acting's kernels was 66 kernels against XLA's 120, but the actor's kernel
  alone took 334 us a step against the critic's 24: slower than XLA's whole update. Session 8
  (``benchmarks/kernel_profile.py``, the kernel cut short after each part): its time is in the
  critic half, whose forward pass the critic kernel also makes, op for op in the Triton IR
  (``benchmarks/triton_ir.py``), in far less time: Triton's code generation, not the work.
  ``update(..., xla_ops=True)`` (``DDPGConfig.fused_update="packed"``) runs the same
  arithmetic as XLA's ops on the flat matrices instead. Session 9 (``benchmarks/aot_ptxas.py``,
  ptxas without a GPU): the actor kernel ran on 32 registers a thread with ~24 KB of spills;
  its backward pass's product onto the action (:func:`_back_narrow` now) set that off.
* one program per seed (``rows_per_program=None``): the whole update in a single
  ``pallas_call``. Measured on one H100 (``benchmarks/update_throughput.py``, 12 seeds): 346 us
  per update at 8 warps against 71 us for XLA's ops: one SM does all of a seed's ~13M
  multiply-adds, its whole-batch activations beyond the registers (``FusedMLP.row_block`` runs
  the batch in row blocks instead, not measured on a GPU yet).

It applies to actor-critic pairs whose trainable parts are ReLU MLPs in Flax's parameter
layout (``params["params"][name]["kernel" | "bias"]``), as :class:`FusedMLP` names them:

* actor: ``tanh(MLP(x_a))`` over ``x_a`` = the cached actor features
  (:class:`arbjax.ddpg.FrozenFeatures`) or the observation;
* critic: ``MLP(concat(x_c, a))`` with one output, ``x_c`` likewise;
* Adam (optax's defaults ``b1=0.9, b2=0.999, eps=1e-8``) at the config's learning rates on
  the named layers; every other leaf frozen (``DDPGNetworks.frozen``).

The step loop carries a :class:`PackedLearner`: every named layer's kernel and bias, online,
target and both Adam moments, zero-padded to power-of-two widths of at least 16 (what Triton's
tensors and tensor-core products need), with the critic's first kernel split into its feature
rows and its action rows (so no concatenation happens in a kernel): per layer for the
one-program kernel, one matrix per net for the row-parallel ones. Zero padding is exact:
padded inputs, weights, gradients and moments stay zero. :func:`pack` and :func:`unpack`
convert at an episode's ends, off the per-step path.

``DDPGConfig.fused_update="on"`` uses the kernels on CUDA GPUs (XLA's ops elsewhere);
``"interpret"`` runs them in Pallas' interpreter on any platform: the same arithmetic, in XLA
on the CPU, which is how the tests check them against :func:`arbjax.ddpg.make_update`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import lax
from jax.experimental import pallas as pl
from optax import tree_utils as otu

# optax.adam's defaults, which the kernel implements (the networks' optimiser must be adam(lr)).
B1, B2, EPS = 0.9, 0.999, 1e-8
_SCALARS = 16  # gamma, tau, critic lr, actor lr, 4 bias corrections, actor gate; padded
DEFAULT_ROWS_PER_PROGRAM = 16  # the networks' specs (`FusedMLP.rows_per_program`): the row-parallel kernels


@dataclasses.dataclass(frozen=True)
class FeatureHead:
    """A frozen head in front of the actor's trainable layers, as acting's kernel computes it:
    ``[MLP(s[skip:]), s[:skip]]`` from the observation ``s``, ReLU between the head's layers and
    none after the last (the paper's ``[head(s_t \\ a^H), a^H]``,
    :func:`arbjax.arbitration.head_features`).

    Attributes:
        path: The head's entry under ``actor_params["params"]``.
        layers: Its dense layers' names under that entry, input to output.
        skip: How many leading observation entries the head skips and the features append.
    """

    path: str
    layers: tuple[str, ...]
    skip: int


@dataclasses.dataclass(frozen=True)
class FusedMLP:
    """Which layers of the actor and the critic the fused update trains.

    Attributes:
        actor_layers: Names under ``actor_params["params"]`` of the actor's trainable dense
            layers, input to output: ReLU between them, ``tanh`` after the last.
        critic_layers: The critic's, likewise; the first reads ``[x_c, action]`` (its kernel's
            first rows the features, its last ``action_size`` rows the action), the last has
            one output (Q), no activation.
        actor_lr, critic_lr: The Adam learning rates the networks' optimisers were built with;
            ``None``: the training config's (``DDPGConfig.actor_lr``, ``critic_lr``), for
            networks whose optimisers the config builds.
        num_warps: Triton warps per program (one program per seed).
        row_block: ``None``: the whole minibatch's activations at once (a 128-row batch
            through a 128-wide layer is a 64 KB tensor per activation; with a handful alive
            at once they spill out of registers). An int (a power of two >= 16 dividing the
            batch): the batch in blocks of that many rows, each block's gradients summed in a
            loop and the weights re-read per block, so only the gradient sums stay alive
            (the same sums, in another order).
        rows_per_program: ``None``: one program per seed does the whole update (above). An
            int (a power of two >= 16 dividing the batch): the update split over the GPU, as
            two kernels with ``batch / rows_per_program`` programs per seed, each the
            gradients of its rows of the minibatch (the critic's loss; then the actor's, on the
            updated critic), and between them and after them XLA's sum over the programs, Adam
            step and Polyak average, on one flat matrix per net (:class:`_NetLayout`), so
            each is one fusion over all the net's parameters. ``row_block`` does not apply.
        acting: With ``rows_per_program``, acting's actor too is one kernel
            (:mod:`arbjax.fused_forward`) reading the learner's flat matrix, where the actor reads
            the observation or ``acting_head`` describes the features it reads; else XLA's ops.
        acting_head: The frozen head acting computes the cached features with
            (:class:`FeatureHead`); ``None``: the actor reads the observation itself (or,
            with cached features, acts through XLA's ops).
        reload_weights: The row-parallel kernels read each weight from the flat matrix where a
            product uses it, again in the backward pass (:class:`_Reloaded`); ``False``: every
            weight once, at the kernel's start, all of them alive through the kernel.
        split_actor: With ``rows_per_program``, the actor's gradient as two kernels: the
            critic's gradient with respect to the action (``ddpg_actor_dq``, the actor's output
            through memory), then the actor's forward pass again and its backward pass
            (``ddpg_actor_back``). As one kernel, ptxas (CUDA 13.0, ``-O3``) compiles it with 32
            registers a thread and ~24 KB of spills at 4 and 16 warps
            (``benchmarks/aot_ptxas.py``); each half alone compiles without that cliff.
    """

    actor_layers: tuple[str, ...]
    critic_layers: tuple[str, ...]
    actor_lr: float | None = None
    critic_lr: float | None = None
    num_warps: int = 4
    row_block: int | None = None
    rows_per_program: int | None = None
    acting: bool = True
    acting_head: FeatureHead | None = None
    reload_weights: bool = True
    split_actor: bool = False


def width(n: int) -> int:
    """The padded width of an ``n``-wide dimension: a power of two, at least 16."""
    return max(16, 1 << (int(n) - 1).bit_length())


def supports_batch(batch_size: int) -> bool:
    """Whether the kernel takes minibatches of ``batch_size`` rows (a power of two >= 16)."""
    return batch_size >= 16 and batch_size & (batch_size - 1) == 0


@struct.dataclass
class PackedLearner:
    """Every field a DDPG update changes, in the kernel's padded layout.

    Each net is a flat tuple ``(W_0, b_0, W_1, b_1, ...)`` of padded arrays; the critic's is
    ``(W_0 features rows, W_0 action rows, b_0, W_1, b_1, ...)``. The moments have the same
    layout as the parameters they belong to.
    """

    actor: tuple[jax.Array, ...]
    target_actor: tuple[jax.Array, ...]
    actor_mu: tuple[jax.Array, ...]
    actor_nu: tuple[jax.Array, ...]
    actor_count: jax.Array  # () int32, Adam's step count
    critic: tuple[jax.Array, ...]
    target_critic: tuple[jax.Array, ...]
    critic_mu: tuple[jax.Array, ...]
    critic_nu: tuple[jax.Array, ...]
    critic_count: jax.Array
    # acting's kernel (`FusedMLP.acting_head`): the frozen head as a `fused_forward.Stage`; else None.
    acting_head: Any = None
    # Where the spec's `rows_per_program` is set: (actor's, critic's) `_NetLayout`, each net then
    # a 1-tuple of its flat matrix; otherwise None.
    layout: Any = struct.field(pytree_node=False, default=None)


# ------------------------------------------------------------------ packing (XLA side)
def _layer(tree: Any, name: str, what: str) -> jax.Array:
    try:
        return tree["params"][name][what]
    except (KeyError, TypeError) as err:
        raise ValueError(f"FusedMLP: no layer params['params'][{name!r}][{what!r}] in the networks' parameters") from err


def _pad(x: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    return jnp.pad(x, [(0, s - d) for s, d in zip(shape, x.shape, strict=True)])


def _pack_net(tree: Any, layers: tuple[str, ...], split: int | None) -> tuple[jax.Array, ...]:
    out = []
    for i, name in enumerate(layers):
        kernel, bias = _layer(tree, name, "kernel"), _layer(tree, name, "bias")
        n_in, n_out = kernel.shape
        if i == 0 and split is not None:
            out += [_pad(kernel[:split], (width(split), width(n_out))),
                    _pad(kernel[split:], (width(n_in - split), width(n_out)))]
        else:
            out.append(_pad(kernel, (width(n_in), width(n_out))))
        out.append(_pad(bias, (width(n_out),)))
    return tuple(out)


def _unpack_net(tree: Any, packed: tuple[jax.Array, ...], layers: tuple[str, ...], split: int | None) -> Any:
    """``tree`` (a Flax parameter dict, or an Adam moment of one) with the named layers read
    back from ``packed``; every other entry as it was."""
    inner = dict(tree["params"])
    pos = 0
    for i, name in enumerate(layers):
        n_in, n_out = _layer(tree, name, "kernel").shape
        if i == 0 and split is not None:
            new_kernel = jnp.concatenate([packed[pos][:split, :n_out], packed[pos + 1][: n_in - split, :n_out]])
            pos += 2
        else:
            new_kernel = packed[pos][:n_in, :n_out]
            pos += 1
        new_bias = packed[pos][:n_out]
        pos += 1
        inner[name] = {**inner[name], "kernel": new_kernel, "bias": new_bias}
    return {**tree, "params": inner}


def _adam_state(opt_state: Any, label: str) -> tuple[jax.Array, Any, Any]:
    found = {}
    for field in ("count", "mu", "nu"):
        hits = otu.tree_get_all_with_path(opt_state, field)
        if len(hits) != 1:
            raise ValueError(f"FusedMLP: the {label} optimiser state must hold one Adam state (one {field!r}), "
                             f"found {len(hits)}; the fused update implements optax.adam")
        found[field] = hits[0][1]
    return found["count"], found["mu"], found["nu"]


def check_networks(spec: FusedMLP, networks: Any, actor_params: Any, critic_params: Any, action_size: int) -> None:
    """Raises ValueError unless ``spec`` describes these networks: the named layers exist and
    chain, the actor ends in ``action_size`` outputs and the critic in one, and every leaf not
    named is frozen (``networks.frozen``), since the fused update trains only the named ones."""
    for label, params, layers in (("actor", actor_params, spec.actor_layers), ("critic", critic_params, spec.critic_layers)):
        if not layers:
            raise ValueError(f"FusedMLP.{label}_layers is empty")
        shapes = [(jnp.shape(_layer(params, n, "kernel")), jnp.shape(_layer(params, n, "bias"))) for n in layers]
        for (k0, _), (k1, _), name in zip(shapes, shapes[1:], layers[1:], strict=False):
            if k0[1] != k1[0]:
                raise ValueError(f"FusedMLP.{label}_layers: {name!r} reads {k1[0]} inputs, the layer before gives {k0[1]}")
        for (kernel, bias), name in zip(shapes, layers, strict=True):
            if len(kernel) != 2 or bias != (kernel[1],):
                raise ValueError(f"FusedMLP.{label}_layers: {name!r} is not a dense layer (kernel {kernel}, bias {bias})")
        out = shapes[-1][0][1]
        want = action_size if label == "actor" else 1
        if out != want:
            raise ValueError(f"FusedMLP.{label}_layers: the last layer {layers[-1]!r} has {out} outputs, expected {want}")
        frozen = networks.frozen(params) if networks.frozen is not None else None
        for path, _ in jax.tree_util.tree_flatten_with_path(params)[0]:
            keys = [getattr(k, "key", None) for k in path]
            named = len(keys) >= 3 and keys[0] == "params" and keys[1] in layers
            if named:
                continue
            flag = frozen
            for k in path:
                flag = flag[k.key] if isinstance(flag, dict) else None
            if flag is not True:
                raise ValueError(f"FusedMLP: the {label}'s leaf {jax.tree_util.keystr(path)} is neither one of "
                                 f"{label}_layers nor frozen (DDPGNetworks.frozen); the fused update would not train it")
    critic_inputs = jnp.shape(_layer(critic_params, spec.critic_layers[0], "kernel"))[0]
    if critic_inputs <= action_size:
        raise ValueError(f"FusedMLP.critic_layers: the first layer reads {critic_inputs} inputs, "
                         f"not features plus {action_size} action entries")


class _Slot(NamedTuple):
    """Where one layer array lies in a net's flat matrix: rows ``[row, row + rows)``, columns
    ``[0, cols)``; ``transposed``: a kernel stored as (out, in)."""

    row: int
    rows: int
    cols: int
    transposed: bool


class _NetLayout(NamedTuple):
    """A net's trainable layers in one ``(height, width)`` matrix (``rows_per_program``).

    Each kernel, zero-padded to power-of-two widths (:func:`width`), takes a block of rows: as
    it is, ``(in, out)``, where ``out >= in``, else transposed, ``(out, in)``, so the matrix is
    as wide as the widest layer and no wider; each bias one row. ``entries`` are the slots in
    the order of the kernel's net lists (``W_0, b_0, ...``; the critic's first kernel as its
    feature rows and its action rows). Entries outside every slot are zero in the parameters
    and the moments (``mask``).
    """

    height: int
    width: int
    entries: tuple[_Slot, ...]

    @property
    def trans(self) -> tuple[bool, ...]:
        return tuple(e.transposed for e in self.entries)

    def mask(self) -> np.ndarray:
        mask = np.zeros((self.height, self.width), bool)
        for e in self.entries:
            mask[e.row:e.row + e.rows, :e.cols] = True
        return mask


def _net_layout(tree: Any, layers: tuple[str, ...], split: int | None) -> _NetLayout:
    pieces = []  # (padded in, padded out) of each kernel piece, then the bias's (None, out)
    for i, name in enumerate(layers):
        n_in, n_out = (int(d) for d in jnp.shape(_layer(tree, name, "kernel")))
        parts = [split, n_in - split] if i == 0 and split is not None else [n_in]
        pieces += [(width(n), width(n_out)) for n in parts] + [(None, width(n_out))]
    cols = max(max(p, q) if p is not None else q for p, q in pieces)
    entries, row = [], 0
    for p, q in pieces:
        if p is None:
            entries.append(_Slot(row, 1, q, False))
            row += 1
        else:
            t = p > q
            entries.append(_Slot(row, q if t else p, p if t else q, t))
            row += entries[-1].rows
    return _NetLayout(height=row, width=cols, entries=tuple(entries))


def _pack_flat(tree: Any, layout: _NetLayout, layers: tuple[str, ...], split: int | None) -> jax.Array:
    """The named layers of ``tree`` (parameters or a moment of them) as ``layout``'s matrix."""
    blocks = []
    for array, slot in zip(_pack_net(tree, layers, split), layout.entries, strict=True):
        array = array.T if slot.transposed else (array if array.ndim == 2 else array[None, :])
        blocks.append(_pad(array, (slot.rows, layout.width)))
    return jnp.concatenate(blocks)


def _unpack_flat(tree: Any, matrix: jax.Array, layout: _NetLayout, layers: tuple[str, ...],
                 split: int | None) -> Any:
    padded = []
    for slot in layout.entries:
        block = matrix[slot.row:slot.row + slot.rows, :slot.cols]
        padded.append(block.T if slot.transposed else block)
    # Back to `_pack_net`'s arrays: biases are the slots of one row that follow each kernel.
    arrays, pos = [], 0
    for i, _ in enumerate(layers):
        n_kernels = 2 if i == 0 and split is not None else 1
        arrays += padded[pos:pos + n_kernels] + [padded[pos + n_kernels][0]]
        pos += n_kernels + 1
    return _unpack_net(tree, tuple(arrays), layers, split)


def _critic_split(critic_params: Any, spec: FusedMLP, action_size: int) -> int:
    return jnp.shape(_layer(critic_params, spec.critic_layers[0], "kernel"))[0] - action_size


def _codecs(spec: FusedMLP, train_state: Any, action_size: int):
    """(layout, actor packer, critic packer, actor unpacker, critic unpacker) for ``spec``: the
    per-layer tuples of the one-program kernels, or the flat matrices of ``rows_per_program``."""
    split = _critic_split(train_state.critic_params, spec, action_size)
    a_layers, c_layers = spec.actor_layers, spec.critic_layers
    if spec.rows_per_program is None:
        return (None, lambda t: _pack_net(t, a_layers, None), lambda t: _pack_net(t, c_layers, split),
                lambda t, p: _unpack_net(t, p, a_layers, None), lambda t, p: _unpack_net(t, p, c_layers, split))
    la = _net_layout(train_state.actor_params, a_layers, None)
    lc = _net_layout(train_state.critic_params, c_layers, split)
    return ((la, lc), lambda t: (_pack_flat(t, la, a_layers, None),),
            lambda t: (_pack_flat(t, lc, c_layers, split),),
            lambda t, p: _unpack_flat(t, p[0], la, a_layers, None),
            lambda t, p: _unpack_flat(t, p[0], lc, c_layers, split))


def pack(spec: FusedMLP, train_state: Any, action_size: int) -> PackedLearner:
    """The learner fields of a :class:`arbjax.ddpg.TrainState` in the kernel's layout."""
    layout, actor, critic, _, _ = _codecs(spec, train_state, action_size)
    a_count, a_mu, a_nu = _adam_state(train_state.actor_opt_state, "actor")
    c_count, c_mu, c_nu = _adam_state(train_state.critic_opt_state, "critic")
    return PackedLearner(
        actor=actor(train_state.actor_params), target_actor=actor(train_state.target_actor_params),
        actor_mu=actor(a_mu), actor_nu=actor(a_nu), actor_count=a_count,
        critic=critic(train_state.critic_params), target_critic=critic(train_state.target_critic_params),
        critic_mu=critic(c_mu), critic_nu=critic(c_nu), critic_count=c_count, layout=layout)


def unpack(spec: FusedMLP, train_state: Any, packed: PackedLearner, action_size: int) -> Any:
    """``train_state`` with its learner fields read back from ``packed``."""
    _, _, _, actor, critic = _codecs(spec, train_state, action_size)
    _, a_mu, a_nu = _adam_state(train_state.actor_opt_state, "actor")
    _, c_mu, c_nu = _adam_state(train_state.critic_opt_state, "critic")
    return train_state.replace(
        actor_params=actor(train_state.actor_params, packed.actor),
        target_actor_params=actor(train_state.target_actor_params, packed.target_actor),
        critic_params=critic(train_state.critic_params, packed.critic),
        target_critic_params=critic(train_state.target_critic_params, packed.target_critic),
        actor_opt_state=otu.tree_set(train_state.actor_opt_state, count=packed.actor_count,
                                     mu=actor(a_mu, packed.actor_mu), nu=actor(a_nu, packed.actor_nu)),
        critic_opt_state=otu.tree_set(train_state.critic_opt_state, count=packed.critic_count,
                                      mu=critic(c_mu, packed.critic_mu), nu=critic(c_nu, packed.critic_nu)))


def actor_params(spec: FusedMLP, params: Any, packed: PackedLearner) -> Any:
    """The actor parameters acting reads: ``params`` with the named layers from ``packed``."""
    if packed.layout is not None:
        return _unpack_flat(params, packed.actor[0], packed.layout[0], spec.actor_layers, None)
    return _unpack_net(params, packed.actor, spec.actor_layers, None)


def pad_inputs(x: jax.Array) -> jax.Array:
    """A minibatch's ``(B, n)`` network input, its columns zero-padded to :func:`width`."""
    return _pad(x, (x.shape[0], width(x.shape[1])))


def minibatch_inputs(batch: Any, cached_features: bool) -> tuple[jax.Array, ...]:
    """:func:`update`'s ``inputs`` from an :class:`arbjax.ddpg.Transition` minibatch: the cached
    actor and critic features of s and s' (``cached_features``, ``DDPGNetworks.features``) or
    the observations, and the action, each padded by :func:`pad_inputs`."""
    if cached_features:
        x = (batch.features[0], batch.next_features[0], batch.features[1], batch.next_features[1])
    else:
        x = (batch.obs, batch.next_obs, batch.obs, batch.next_obs)
    for name, value in (("actor features", x[0]), ("critic features", x[2])):
        if getattr(value, "ndim", None) != 2:
            raise ValueError(f"fused update: the {name} must be one (batch, n) array, got {jax.tree.map(jnp.shape, value)}")
    return tuple(pad_inputs(v) for v in (*x, batch.action))


def hyperparameters(spec: FusedMLP, config: Any) -> tuple[Any, ...]:
    """:func:`update`'s ``hyper``: ``(gamma, tau, critic_lr, actor_lr)`` of an
    :class:`arbjax.ddpg.DDPGConfig`, the learning rates the spec's where it names them."""
    return (config.gamma, config.tau, config.critic_lr if spec.critic_lr is None else spec.critic_lr,
            config.actor_lr if spec.actor_lr is None else spec.actor_lr)


# ------------------------------------------------------------------ the kernel
def _dot(a: jax.Array, b: jax.Array) -> jax.Array:  # a @ b
    return jnp.dot(a, b, preferred_element_type=jnp.float32)


def _dot_tn(a: jax.Array, b: jax.Array) -> jax.Array:  # a^T @ b
    return lax.dot_general(a, b, (((0,), (0,)), ((), ())), preferred_element_type=jnp.float32)


def _dot_nt(a: jax.Array, b: jax.Array) -> jax.Array:  # a @ b^T
    return lax.dot_general(a, b, (((1,), (1,)), ((), ())), preferred_element_type=jnp.float32)


def _first_column(x: jax.Array) -> jax.Array:
    return jnp.sum(jnp.where(lax.broadcasted_iota(jnp.int32, x.shape, 1) == 0, x, 0.0), axis=1)


def _on_first_column(v: jax.Array, shape: tuple[int, int]) -> jax.Array:
    return jnp.where(lax.broadcasted_iota(jnp.int32, shape, 1) == 0, v[:, None], 0.0)


# A net is a list of its layers' arrays (W_0, b_0, W_1, b_1, ...; the critic's first kernel in
# two, its feature rows then its action rows) and `trans`, one flag per entry: the kernel stored
# transposed, (out, in) (`_NetLayout`; the one-program kernels store none so). A bias is (n,) or
# a (1, n) row (the row-parallel kernels read it so from their flat matrix).
def _apply(h, w, transposed):  # h @ W
    return _dot_nt(h, w) if transposed else _dot(h, w)


def _back(dz, w, transposed):  # dz @ W^T
    return _dot(dz, w) if transposed else _dot_nt(dz, w)


def _back_narrow(dz, w, transposed):  # dz @ W^T for a narrow W^T (n outputs): a row reduction each
    """``_back`` one output column at a time, each a sum over ``dz``'s row: for the critic's
    action rows (n = the action's padded width). As one product, in the actor's update kernel,
    Triton's code for it made ptxas drop to 32 registers a thread with ~22 KB of spills at every
    warp count (``benchmarks/aot_ptxas.py``); this way the kernel cut after that pass keeps 255
    registers at 4 warps and spills nothing at 8."""
    axis = 1 if transposed else 0  # the stored matrix's `in` axis
    n = w.shape[axis]
    slot = lax.broadcasted_iota(jnp.int32, w.shape, axis)
    cols = lax.broadcasted_iota(jnp.int32, (dz.shape[0], n), 1)
    out = jnp.zeros((dz.shape[0], n), jnp.float32)
    for j in range(n):
        w_j = jnp.sum(jnp.where(slot == j, w, 0.0), axis=axis)  # W^T's column j, (H,)
        out = jnp.where(cols == j, jnp.sum(dz * w_j[None, :], axis=1)[:, None], out)
    return out


def _kernel_grad(h, dz, transposed):  # dL/dW (stored as W is)
    return _dot_tn(dz, h) if transposed else _dot_tn(h, dz)


def _row(b):
    return b if b.ndim == 2 else b[None, :]


def _bias_grad(dz, like):
    return jnp.sum(dz, axis=0, keepdims=like.ndim == 2)


def _plain(net):
    return (False,) * len(net)


def _actor_forward(net, x, trans=None):
    """tanh(MLP(x)); returns the output and every layer's input and pre-activation."""
    trans = trans or _plain(net)
    inputs, pre = [], []
    h = x
    n = len(net) // 2
    for i in range(n):
        inputs.append(h)
        z = _apply(h, net[2 * i], trans[2 * i]) + _row(net[2 * i + 1])
        pre.append(z)
        h = jnp.tanh(z) if i == n - 1 else jnp.maximum(z, 0.0)
    return h, inputs, pre


def _critic_forward(net, x, a, trans=None):
    """MLP([x, a]) -> (q (B,), layer inputs (after the first), pre-activations)."""
    trans = trans or _plain(net)
    z = _apply(x, net[0], trans[0]) + _apply(a, net[1], trans[1]) + _row(net[2])
    inputs, pre = [], [z]
    for i in range((len(net) - 3) // 2):
        h = jnp.maximum(z, 0.0)
        inputs.append(h)
        z = _apply(h, net[3 + 2 * i], trans[3 + 2 * i]) + _row(net[4 + 2 * i])
        pre.append(z)
    return _first_column(z), inputs, pre


def _critic_backward(net, x, a, inputs, pre, dq, with_params: bool, trans=None, narrow: bool = True):
    """Back-propagates dL/dq (B,) through the critic: (parameter gradients or None, dL/da);
    ``narrow``: dL/da by :func:`_back_narrow` (in kernels), else as one product (XLA's ops)."""
    trans = trans or _plain(net)
    dz = _on_first_column(dq, pre[-1].shape)
    grads = [None] * len(net)
    for i in reversed(range(len(inputs))):  # the layers after the first
        if with_params:
            grads[3 + 2 * i] = _kernel_grad(inputs[i], dz, trans[3 + 2 * i])
            grads[4 + 2 * i] = _bias_grad(dz, net[4 + 2 * i])
        dz = _back(dz, net[3 + 2 * i], trans[3 + 2 * i]) * (pre[i] > 0.0)
    if with_params:
        grads[0], grads[1] = _kernel_grad(x, dz, trans[0]), _kernel_grad(a, dz, trans[1])
        grads[2] = _bias_grad(dz, net[2])
    return grads, (_back_narrow if narrow else _back)(dz, net[1], trans[1])


def _actor_backward(net, inputs, pre, out, da, trans=None):
    trans = trans or _plain(net)
    dz = da * (1.0 - out * out)  # tanh'
    grads = [None] * len(net)
    for i in reversed(range(len(net) // 2)):
        grads[2 * i] = _kernel_grad(inputs[i], dz, trans[2 * i])
        grads[2 * i + 1] = _bias_grad(dz, net[2 * i + 1])
        if i:
            dz = _back(dz, net[2 * i], trans[2 * i]) * (pre[i - 1] > 0.0)
    return grads


def _adam(p, g, m, v, lr, bc1, bc2):
    """optax.adam(lr) then optax.apply_updates, in optax's order of operations."""
    m = (1.0 - B1) * g + B1 * m
    v = (1.0 - B2) * (g * g) + B2 * v
    u = (m / bc1) / (jnp.sqrt(v / bc2) + EPS)
    return p + u * -lr, m, v


def _split_refs(n_actor: int, n_critic: int, refs):
    n_in = 1 + 7 + 4 * n_actor + 4 * n_critic
    ins, outs = refs[:n_in], refs[n_in:]
    chunks = ins[8:]
    nets = [chunks[i * n_actor:(i + 1) * n_actor] for i in range(4)]
    chunks = chunks[4 * n_actor:]
    nets += [chunks[i * n_critic:(i + 1) * n_critic] for i in range(4)]
    o = outs[:-1]
    o_nets = [o[i * n_actor:(i + 1) * n_actor] for i in range(4)]
    o = o[4 * n_actor:]
    o_nets += [o[i * n_critic:(i + 1) * n_critic] for i in range(4)]
    return ins[0], ins[1:8], nets, o_nets, outs[-1]


def _scalars(ref):
    """(gamma, tau, critic lr, actor lr, critic bias corrections (2), actor's (2), actor gate)."""
    return tuple(ref[i] for i in range(9))


def _step_and_store(params, grads, mu, nu, target, out, lr, bc1, bc2, tau, keep=None):
    """Adam and the Polyak average for each leaf, written to ``out`` = (params, target, mu, nu)
    refs; the old values kept where ``keep`` is false (``None``: never kept). Returns the new
    parameters."""
    o_params, o_target, o_mu, o_nu = out
    new = []
    for i, (old, g) in enumerate(zip(params, grads, strict=True)):
        m_old, v_old, t_old = mu[i][...], nu[i][...], target[i][...]
        p, m, v = _adam(old, g, m_old, v_old, lr, bc1, bc2)
        t = t_old + tau * (p - t_old)
        if keep is not None:
            p, m, v, t = (jnp.where(keep, a, b) for a, b in ((p, old), (m, m_old), (v, v_old), (t, t_old)))
        o_params[i][...] = p
        o_mu[i][...] = m
        o_nu[i][...] = v
        o_target[i][...] = t
        new.append(p)
    return new


def _kernel_blocked(n_actor: int, n_critic: int, rows: int, interpret: bool, *refs):
    """The update of `_kernel`, the minibatch in blocks of `rows` rows (`FusedMLP.row_block`)."""
    scalars, batch, nets, o_nets, o_metrics = _split_refs(n_actor, n_critic, refs)
    actor, t_actor, a_mu, a_nu, critic, t_critic, c_mu, c_nu = nets
    o_actor, o_t_actor, o_a_mu, o_a_nu, o_critic, o_t_critic, o_c_mu, o_c_nu = o_nets
    gamma, tau, critic_lr, actor_lr, c_bc1, c_bc2, a_bc1, a_bc2, gate = _scalars(scalars)
    xa_ref, xa_next_ref, xc_ref, xc_next_ref, action_ref, reward_ref, terminated_ref = batch
    batch_size = reward_ref.shape[0]
    load = lambda rs: [r[...] for r in rs]  # noqa: E731

    def block(ref, i):
        index = pl.ds(i * rows, rows)
        return ref[index] if len(ref.shape) == 1 else ref[index, :]

    def zeros(rs):
        return tuple(jnp.zeros(r.shape, jnp.float32) for r in rs)

    # Critic: the gradient of mean((Q - y)^2), summed over the blocks.
    def critic_block(i, carry):
        grads, loss_sum, q_sum = carry
        crit = load(critic)
        next_action, _, _ = _actor_forward(load(t_actor), block(xa_next_ref, i))
        next_q, _, _ = _critic_forward(load(t_critic), block(xc_next_ref, i), next_action)
        y = block(reward_ref, i) + gamma * (1.0 - block(terminated_ref, i)) * next_q
        xc, action = block(xc_ref, i), block(action_ref, i)
        q, inputs, pre = _critic_forward(crit, xc, action)
        diff = q - y
        g, _ = _critic_backward(crit, xc, action, inputs, pre, diff * (2.0 / batch_size), True)
        return (tuple(a + b for a, b in zip(grads, g, strict=True)),
                loss_sum + jnp.sum(diff * diff), q_sum + jnp.sum(q))

    zero = jnp.zeros((), jnp.float32)
    grads, loss_sum, q_sum = lax.fori_loop(0, batch_size // rows, critic_block, (zeros(critic), zero, zero))
    _step_and_store(load(critic), grads, c_mu, c_nu, t_critic, (o_critic, o_t_critic, o_c_mu, o_c_nu),
                    critic_lr, c_bc1, c_bc2, tau)
    if not interpret:  # the updated critic, just written, is read back by every thread below
        from jax.experimental.pallas import triton as pl_triton

        pl_triton.debug_barrier()

    # Actor: the gradient of -mean(Q(s, mu(s))) through the updated critic, summed likewise.
    def actor_block(i, carry):
        grads, q_sum = carry
        act, crit = load(actor), load(o_critic)
        xa, xc = block(xa_ref, i), block(xc_ref, i)
        mu, a_inputs, a_pre = _actor_forward(act, xa)
        q_pi, inputs, pre = _critic_forward(crit, xc, mu)
        _, d_mu = _critic_backward(crit, xc, mu, inputs, pre, jnp.full_like(q_pi, -1.0 / batch_size), False)
        g = _actor_backward(act, a_inputs, a_pre, mu, d_mu)
        return tuple(a + b for a, b in zip(grads, g, strict=True)), q_sum + jnp.sum(q_pi)

    grads, q_pi_sum = lax.fori_loop(0, batch_size // rows, actor_block, (zeros(actor), zero))
    _step_and_store(load(actor), grads, a_mu, a_nu, t_actor, (o_actor, o_t_actor, o_a_mu, o_a_nu),
                    actor_lr, a_bc1, a_bc2, tau, keep=gate > 0.0)

    o_metrics[0] = loss_sum / batch_size
    o_metrics[1] = -q_pi_sum / batch_size
    o_metrics[2] = q_sum / batch_size


def _kernel(n_actor: int, n_critic: int, *refs):
    scalars, batch, nets, o_nets, o_metrics = _split_refs(n_actor, n_critic, refs)
    actor, t_actor, a_mu, a_nu, critic, t_critic, c_mu, c_nu = nets
    o_actor, o_t_actor, o_a_mu, o_a_nu, o_critic, o_t_critic, o_c_mu, o_c_nu = o_nets

    gamma, tau, critic_lr, actor_lr, c_bc1, c_bc2, a_bc1, a_bc2, gate = _scalars(scalars)
    xa, xa_next, xc, xc_next, action, reward, terminated = (r[...] for r in batch)
    load = lambda rs: [r[...] for r in rs]  # noqa: E731
    crit = load(critic)

    # Critic: y = r + gamma (1 - d) Q'(s', mu'(s')), then one Adam step on mean((Q - y)^2).
    next_action, _, _ = _actor_forward(load(t_actor), xa_next)
    next_q, _, _ = _critic_forward(load(t_critic), xc_next, next_action)
    y = reward + gamma * (1.0 - terminated) * next_q
    q, inputs, pre = _critic_forward(crit, xc, action)
    batch_size = q.shape[0]
    diff = q - y
    grads, _ = _critic_backward(crit, xc, action, inputs, pre, diff * (2.0 / batch_size), True)
    new_crit = _step_and_store(crit, grads, c_mu, c_nu, t_critic, (o_critic, o_t_critic, o_c_mu, o_c_nu),
                               critic_lr, c_bc1, c_bc2, tau)

    # Actor: one Adam step on -mean(Q(s, mu(s))) with the updated critic, kept where `gate`.
    act = load(actor)
    mu, a_inputs, a_pre = _actor_forward(act, xa)
    q_pi, inputs, pre = _critic_forward(new_crit, xc, mu)
    _, d_mu = _critic_backward(new_crit, xc, mu, inputs, pre, jnp.full_like(q_pi, -1.0 / batch_size), False)
    grads = _actor_backward(act, a_inputs, a_pre, mu, d_mu)
    _step_and_store(act, grads, a_mu, a_nu, t_actor, (o_actor, o_t_actor, o_a_mu, o_a_nu),
                    actor_lr, a_bc1, a_bc2, tau, keep=gate > 0.0)

    o_metrics[0] = jnp.mean(diff * diff)
    o_metrics[1] = -jnp.mean(q_pi)
    o_metrics[2] = jnp.mean(q)


class _Reloaded:
    """A net's layer arrays as a sequence that reads entry ``i`` from the kernel's flat-matrix
    ref each time it is indexed, so a weight is loaded where a product uses it (and again in
    the backward pass) instead of every weight at the kernel's start, all of them alive in
    registers at once (``FusedMLP.reload_weights``)."""

    def __init__(self, ref, layout: _NetLayout):
        self._ref, self._layout = ref, layout

    def __len__(self) -> int:
        return len(self._layout.entries)

    def __getitem__(self, i: int) -> jax.Array:
        e = self._layout.entries[i]
        return self._ref[pl.ds(e.row, e.rows), pl.ds(0, e.cols)]


def _load_flat(ref, layout: _NetLayout, reload: bool = False):
    """The layout's arrays from a kernel's ref: all read now, or (``reload``) read at each use."""
    if reload:
        return _Reloaded(ref, layout)
    return [ref[pl.ds(e.row, e.rows), pl.ds(0, e.cols)] for e in layout.entries]


def _store_flat(ref, layout: _NetLayout, arrays) -> None:
    for e, x in zip(layout.entries, arrays, strict=True):
        ref[pl.ds(e.row, e.rows), pl.ds(0, e.cols)] = x


def _critic_grad(la: _NetLayout, lc: _NetLayout, batch_size: int, gamma, xa_next, xc_next, xc, action, reward,
                 terminated, t_actor, t_critic, critic):
    """Rows' part of the critic's gradient of mean((Q - y)^2): (gradients in ``critic``'s
    entries, sum of squared TD errors, sum of Q). Nets are sequences of layer arrays; the rest
    arrays of the rows. A row-parallel kernel's body, and XLA's on the whole batch."""
    next_action, _, _ = _actor_forward(t_actor, xa_next, la.trans)
    next_q, _, _ = _critic_forward(t_critic, xc_next, next_action, lc.trans)
    y = reward + gamma * (1.0 - terminated) * next_q
    q, inputs, pre = _critic_forward(critic, xc, action, lc.trans)
    diff = q - y
    grads, _ = _critic_backward(critic, xc, action, inputs, pre, diff * (2.0 / batch_size), True, lc.trans)
    return grads, jnp.sum(diff * diff), jnp.sum(q)


def _action_grad(la: _NetLayout, lc: _NetLayout, batch_size: int, xa, xc, actor, critic, narrow: bool = True):
    """Rows' dL/dmu of -mean(Q(s, mu(s))) through the critic: (the actor's forward pass as
    ``_actor_forward`` returns it, dL/dmu, sum of Q(s, mu(s)))."""
    forward = _actor_forward(actor, xa, la.trans)
    mu = forward[0]
    q_pi, inputs, pre = _critic_forward(critic, xc, mu, lc.trans)
    _, d_mu = _critic_backward(critic, xc, mu, inputs, pre, jnp.full_like(q_pi, -1.0 / batch_size), False, lc.trans,
                               narrow)
    return forward, d_mu, jnp.sum(q_pi)


def _actor_grad(la: _NetLayout, lc: _NetLayout, batch_size: int, xa, xc, actor, critic, narrow: bool = True):
    """Rows' part of the actor's gradient of -mean(Q(s, mu(s))): (gradients, sum of Q(s, mu(s)))."""
    (mu, a_inputs, a_pre), d_mu, q_sum = _action_grad(la, lc, batch_size, xa, xc, actor, critic, narrow)
    return _actor_backward(actor, a_inputs, a_pre, mu, d_mu, la.trans), q_sum


def _critic_rows_kernel(la: _NetLayout, lc: _NetLayout, batch_size: int, reload: bool, *refs):
    """One block of rows' part of the critic's gradient (`rows_per_program`)."""
    scalars, xa_next, xc_next, xc, action, reward, terminated, t_actor, t_critic, critic, o_grad, o_sums = refs
    grads, loss_sum, q_sum = _critic_grad(
        la, lc, batch_size, scalars[0], xa_next[...], xc_next[...], xc[...], action[...], reward[...],
        terminated[...], _load_flat(t_actor, la, reload), _load_flat(t_critic, lc, reload),
        _load_flat(critic, lc, reload))
    _store_flat(o_grad, lc, grads)
    o_sums[0] = loss_sum
    o_sums[1] = q_sum


def _actor_dq_rows_kernel(la: _NetLayout, lc: _NetLayout, batch_size: int, reload: bool, *refs):
    """``split_actor``'s first kernel: one block of rows' dL/dmu through the critic."""
    xa, xc, actor, critic, o_dmu, o_sums = refs
    _, o_dmu[...], o_sums[0] = _action_grad(la, lc, batch_size, xa[...], xc[...], _load_flat(actor, la, reload),
                                            _load_flat(critic, lc, reload))


def _actor_back_rows_kernel(la: _NetLayout, reload: bool, *refs):
    """``split_actor``'s second kernel: the actor's forward pass again, then its gradient."""
    xa, d_mu, actor, o_grad = refs
    net = _load_flat(actor, la, reload)
    mu, a_inputs, a_pre = _actor_forward(net, xa[...], la.trans)
    _store_flat(o_grad, la, _actor_backward(net, a_inputs, a_pre, mu, d_mu[...], la.trans))


def _actor_rows_kernel(la: _NetLayout, lc: _NetLayout, batch_size: int, reload: bool, *refs):
    """One block of rows' part of the actor's gradient (`rows_per_program`)."""
    xa, xc, actor, critic, o_grad, o_sums = refs
    grads, q_sum = _actor_grad(la, lc, batch_size, xa[...], xc[...], _load_flat(actor, la, reload),
                               _load_flat(critic, lc, reload))
    _store_flat(o_grad, la, grads)
    o_sums[0] = q_sum


def _slots(matrix: jax.Array, layout: _NetLayout) -> list[jax.Array]:
    """A net's layer arrays, sliced from its flat matrix (as the kernels read them)."""
    return [matrix[e.row:e.row + e.rows, :e.cols] for e in layout.entries]


def _flat(layout: _NetLayout, arrays) -> jax.Array:
    """The layer arrays (as :func:`_slots` gives them) back in one flat matrix, zeros elsewhere."""
    return jnp.concatenate([_pad(a, (e.rows, layout.width)) for e, a in zip(layout.entries, arrays, strict=True)])


def _update_rows(spec: FusedMLP, packed: PackedLearner, inputs, reward, terminated, hyper, gate, counts,
                 interpret: bool, xla_ops: bool = False):
    """`update` with `rows_per_program`: two row-parallel kernels, XLA's Adam and Polyak steps
    (``xla_ops``: the kernels' arithmetic as XLA's ops instead, on the whole batch)."""
    la, lc = packed.layout
    batch_size, rows = inputs[0].shape[0], spec.rows_per_program
    programs = batch_size // rows
    gamma, tau, critic_lr, actor_lr = (jnp.asarray(h, jnp.float32) for h in hyper)
    (c_count, c_bc1, c_bc2), (a_count, a_bc1, a_bc2) = counts
    kwargs = compiler_params(spec.num_warps, interpret)

    def rows_of(x):
        return pl.BlockSpec((rows,) + x.shape[1:], lambda i: (i,) + (0,) * (x.ndim - 1))

    def whole(x):
        return pl.BlockSpec(x.shape, lambda i: (0,) * x.ndim)

    def call(kernel, name, layout, args, blocked):
        """The kernel over a grid of `programs`; `args[i]` in blocks of rows where `blocked[i]`."""
        grad_shape = (programs, layout.height, layout.width)
        return pl.pallas_call(
            kernel, grid=(programs,), name=name, interpret=interpret,
            in_specs=[rows_of(x) if b else whole(x) for x, b in zip(args, blocked, strict=True)],
            out_specs=[pl.BlockSpec((None, layout.height, layout.width), lambda i: (i, 0, 0)),
                       pl.BlockSpec((None, _SCALARS), lambda i: (i, 0))],
            out_shape=[jax.ShapeDtypeStruct(grad_shape, jnp.float32),
                       jax.ShapeDtypeStruct((programs, _SCALARS), jnp.float32)], **kwargs)(*args)

    def step(layout, params, mu, nu, target, parts, lr, bc1, bc2):
        # The programs' parts summed (as adds, which XLA fuses with the rest into one kernel);
        # entries outside the layout's slots, which no program writes, are dropped.
        grad = jnp.where(layout.mask(), sum(parts[i] for i in range(programs)), 0.0)
        new, m, v = _adam(params, grad, mu, nu, lr, bc1, bc2)
        return new, m, v, target + tau * (new - target)

    xa, xa_next, xc, xc_next, action = inputs
    if xla_ops:  # the same arithmetic on the whole batch, as XLA's ops: one "program"
        programs = 1
        grads, loss_sum, q_sum = _critic_grad(
            la, lc, batch_size, gamma, xa_next, xc_next, xc, action, reward, terminated,
            _slots(packed.target_actor[0], la), _slots(packed.target_critic[0], lc), _slots(packed.critic[0], lc))
        parts, sums = _flat(lc, grads)[None], jnp.stack([loss_sum, q_sum])[None]
    else:
        scalars = jnp.zeros((_SCALARS,), jnp.float32).at[0].set(gamma)
        parts, sums = call(lambda *r: _critic_rows_kernel(la, lc, batch_size, spec.reload_weights, *r),
                           "ddpg_critic_rows", lc,
                           (scalars, xa_next, xc_next, xc, action, reward, terminated,
                            packed.target_actor[0], packed.target_critic[0], packed.critic[0]),
                           (False,) + (True,) * 6 + (False,) * 3)
    critic, c_mu, c_nu, t_critic = step(lc, packed.critic[0], packed.critic_mu[0], packed.critic_nu[0],
                                        packed.target_critic[0], parts, critic_lr, c_bc1, c_bc2)
    if xla_ops:
        grads, q_sum = _actor_grad(la, lc, batch_size, xa, xc, _slots(packed.actor[0], la), _slots(critic, lc),
                                   narrow=False)
        a_parts, a_sums = _flat(la, grads)[None], q_sum[None, None]
    elif spec.split_actor:
        e = lc.entries[1]  # the critic's action rows
        action_width = e.cols if e.transposed else e.rows  # the action's padded width
        d_mu, a_sums = pl.pallas_call(
            lambda *r: _actor_dq_rows_kernel(la, lc, batch_size, spec.reload_weights, *r), grid=(programs,),
            name="ddpg_actor_dq", interpret=interpret,
            in_specs=[rows_of(xa), rows_of(xc), whole(packed.actor[0]), whole(critic)],
            out_specs=[pl.BlockSpec((rows, action_width), lambda i: (i, 0)),
                       pl.BlockSpec((None, _SCALARS), lambda i: (i, 0))],
            out_shape=[jax.ShapeDtypeStruct((batch_size, action_width), jnp.float32),
                       jax.ShapeDtypeStruct((programs, _SCALARS), jnp.float32)], **kwargs)(
            xa, xc, packed.actor[0], critic)
        a_parts = pl.pallas_call(
            lambda *r: _actor_back_rows_kernel(la, spec.reload_weights, *r), grid=(programs,),
            name="ddpg_actor_back", interpret=interpret,
            in_specs=[rows_of(xa), rows_of(d_mu), whole(packed.actor[0])],
            out_specs=pl.BlockSpec((None, la.height, la.width), lambda i: (i, 0, 0)),
            out_shape=jax.ShapeDtypeStruct((programs, la.height, la.width), jnp.float32), **kwargs)(
            xa, d_mu, packed.actor[0])
    else:
        a_parts, a_sums = call(lambda *r: _actor_rows_kernel(la, lc, batch_size, spec.reload_weights, *r),
                               "ddpg_actor_rows", la, (xa, xc, packed.actor[0], critic), (True, True, False, False))
    new_actor = step(la, packed.actor[0], packed.actor_mu[0], packed.actor_nu[0], packed.target_actor[0],
                     a_parts, actor_lr, a_bc1, a_bc2)
    old_actor = (packed.actor[0], packed.actor_mu[0], packed.actor_nu[0], packed.target_actor[0])
    actor, a_mu, a_nu, t_actor = (jnp.where(gate, n, o) for n, o in zip(new_actor, old_actor, strict=True))
    new = PackedLearner(
        actor=(actor,), target_actor=(t_actor,), actor_mu=(a_mu,), actor_nu=(a_nu,),
        actor_count=jnp.where(gate, a_count, packed.actor_count), critic=(critic,), target_critic=(t_critic,),
        critic_mu=(c_mu,), critic_nu=(c_nu,), critic_count=c_count, acting_head=packed.acting_head,
        layout=packed.layout)
    return new, {"critic_loss": jnp.sum(sums[:, 0]) / batch_size, "actor_loss": -jnp.sum(a_sums[:, 0]) / batch_size,
                 "q_mean": jnp.sum(sums[:, 1]) / batch_size}


def compiler_params(num_warps: int, interpret: bool) -> dict[str, Any]:
    """``pallas_call``'s Triton settings (none for the interpreter); also
    :mod:`arbjax.fused_forward`'s."""
    if interpret:
        return {}
    from jax.experimental.pallas import triton as pl_triton

    return {"compiler_params": pl_triton.CompilerParams(num_warps=num_warps, num_stages=1)}


def _increment(count: jax.Array) -> jax.Array:
    return jnp.where(count < jnp.iinfo(jnp.int32).max, count + 1, count)


def update(spec: FusedMLP, packed: PackedLearner, inputs: tuple[jax.Array, ...], reward: jax.Array,
           terminated: jax.Array, hyper: tuple[jax.Array, ...], actor_gate: jax.typing.ArrayLike,
           interpret: bool = False, xla_ops: bool = False) -> tuple[PackedLearner, dict[str, jax.Array]]:
    """One DDPG update (the same as :func:`arbjax.ddpg.make_update`'s) in one kernel.

    Args:
        spec: The layers it trains (:class:`FusedMLP`).
        packed: The learner fields (:func:`pack`).
        inputs: ``(x_a, x_a', x_c, x_c', action)``, each ``(B, n)`` padded by
            :func:`pad_inputs`; ``B`` a power of two >= 16 (:func:`supports_batch`).
        reward, terminated: ``(B,)``.
        hyper: ``(gamma, tau, critic_lr, actor_lr)``, scalars (may be traced).
        actor_gate: Whether the actor and its target learn (may be traced).
        interpret: Run the kernel in Pallas' interpreter (any platform; for tests).
        xla_ops: No kernel: the row-parallel kernels' arithmetic as XLA's ops on the whole
            batch, on the same flat matrices (``DDPGConfig.fused_update="packed"``; any
            platform). Needs ``FusedMLP.rows_per_program``'s layout.

    Returns:
        ``(packed, metrics)``: ``critic_loss`` (before the step), ``actor_loss``, ``q_mean``.
    """
    batch_size = inputs[0].shape[0]
    if not supports_batch(batch_size):
        raise ValueError(f"fused update: batch size {batch_size} is not a power of two >= 16")
    gamma, tau, critic_lr, actor_lr = hyper
    c_count, a_count = _increment(packed.critic_count), _increment(packed.actor_count)
    gate = jnp.asarray(actor_gate, bool)
    # Per net: Adam's step count after this update and its two bias corrections.
    counts = tuple((n, 1 - B1 ** n, 1 - B2 ** n) for n in (c_count, a_count))
    if (spec.rows_per_program is None) != (packed.layout is None):
        raise ValueError(f"fused update: FusedMLP.rows_per_program={spec.rows_per_program} but the learner was "
                         f"packed {'without' if packed.layout is None else 'with'} it")
    if spec.rows_per_program is not None:
        rows = spec.rows_per_program
        if not (supports_batch(rows) and batch_size % rows == 0):
            raise ValueError(f"FusedMLP.rows_per_program={rows}: must be a power of two >= 16 dividing the "
                             f"batch size {batch_size}")
        return _update_rows(spec, packed, inputs, reward, terminated, hyper, gate, counts, interpret, xla_ops)
    if xla_ops:
        raise ValueError("fused update: xla_ops needs the row-parallel layout (FusedMLP.rows_per_program)")
    scalars = jnp.zeros((_SCALARS,), jnp.float32).at[:9].set(jnp.stack([
        jnp.asarray(x, jnp.float32) for x in (gamma, tau, critic_lr, actor_lr, *counts[0][1:], *counts[1][1:], gate)]))
    nets = (packed.actor, packed.target_actor, packed.actor_mu, packed.actor_nu,
            packed.critic, packed.target_critic, packed.critic_mu, packed.critic_nu)
    flat = [x for net in nets for x in net]
    out_shape = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in flat] + [jax.ShapeDtypeStruct((_SCALARS,), jnp.float32)]
    n_actor, n_critic = len(packed.actor), len(packed.critic)
    kwargs = compiler_params(spec.num_warps, interpret)
    if spec.row_block is None:
        kernel = lambda *refs: _kernel(n_actor, n_critic, *refs)  # noqa: E731
    else:
        if not (supports_batch(spec.row_block) and batch_size % spec.row_block == 0):
            raise ValueError(f"FusedMLP.row_block={spec.row_block}: must be a power of two >= 16 dividing the "
                             f"batch size {batch_size}")
        kernel = lambda *refs: _kernel_blocked(n_actor, n_critic, spec.row_block, interpret, *refs)  # noqa: E731
    outs = pl.pallas_call(
        kernel,
        out_shape=out_shape, interpret=interpret, name="ddpg_fused_update", **kwargs,
    )(scalars, *inputs, reward, terminated, *flat)
    nets = []
    for i, n in enumerate((n_actor,) * 4 + (n_critic,) * 4):
        start = sum(((n_actor,) * 4 + (n_critic,) * 4)[:i])
        nets.append(tuple(outs[start:start + n]))
    metrics = outs[-1]
    new = PackedLearner(
        actor=nets[0], target_actor=nets[1], actor_mu=nets[2], actor_nu=nets[3],
        actor_count=jnp.where(gate, a_count, packed.actor_count),
        critic=nets[4], target_critic=nets[5], critic_mu=nets[6], critic_nu=nets[7], critic_count=c_count,
        acting_head=packed.acting_head)
    return new, {"critic_loss": metrics[0], "actor_loss": metrics[1], "q_mean": metrics[2]}
