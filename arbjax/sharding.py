"""Programs (seeds, sweep members, reward variants) spread over many accelerators.

The training state of a run is a pytree whose every leaf has a leading *program* axis (seeds x
reward variants, variant-major). This module shards that axis over a one-axis device mesh with
JAX's own machinery (`jax.sharding.Mesh`, `NamedSharding`, `PartitionSpec("programs")`, a `jit`
with output shardings): each device runs `jax.vmap` over its share of the programs, and since
programs never talk to each other nothing crosses devices while they train (except one gather
per call where padding was needed, see `sharded_vmap`).

Padding rule: a sharded axis must divide evenly over the devices, so the program axis is padded
to the next multiple of the device count by repeating the last program's inputs (its key, its
variant id, its state). The padding programs compute a copy of the last program, which keeps them
finite and cheap to reason about; their outputs are dropped before anything is returned. With 1
device nothing is padded and the code path is the same.

Typical use (what `arbjax.train.Program` does):

    mesh = make_mesh(num_devices)                    # None: every device
    init = sharded_vmap(trainer.init, mesh)          # (keys, variant_ids) -> state
    run = sharded_vmap(lambda s, v: trainer.run_episodes(s, v, chunk), mesh)
    state = init(keys, variant_ids)                  # (programs, ...) leaves, sharded
    state, metrics = run(state, variant_ids)
    save(unshard(state))                             # numpy on the host, unpadded

Multi-host: call `initialize_distributed_from_env()` first thing in every process, before any
JAX array exists; `jax.devices()` then lists the devices of all hosts and the same code runs the
global program. `unshard` is then a collective every process calls; `is_primary` and `barrier`
let process 0 alone write files (see docs/multi_gpu.md).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from arbjax import compilation

AXIS = "programs"

ENV_COORDINATOR = "ARBJAX_COORDINATOR"
ENV_NUM_PROCESSES = "ARBJAX_NUM_PROCESSES"
ENV_PROCESS_ID = "ARBJAX_PROCESS_ID"
ENV_LOCAL_DEVICE_IDS = "ARBJAX_LOCAL_DEVICE_IDS"


def make_mesh(num_devices: int | None = None) -> Mesh:
    """A one-axis mesh named `"programs"` over the first `num_devices` devices.

    Args:
        num_devices: how many devices; None for all of `jax.devices()` (with several processes,
            the devices of every process).

    Returns:
        The mesh.

    Raises:
        ValueError: naming `num_devices` if it is not an integer in [1, available].
    """
    devices = jax.devices()
    n = len(devices) if num_devices is None else num_devices
    if not isinstance(n, int | np.integer) or isinstance(n, bool) or not 1 <= n <= len(devices):
        raise ValueError(f"num_devices={num_devices!r}: must be an integer in [1, {len(devices)}] "
                         f"({len(devices)} {devices[0].platform} device(s) available)")
    return Mesh(np.asarray(devices[:n]), (AXIS,))


def program_sharding(mesh: Mesh) -> NamedSharding:
    """The sharding of a program-axis array: axis 0 split over the mesh, other axes whole."""
    return NamedSharding(mesh, PartitionSpec(AXIS))


def num_programs(tree: Any) -> int:
    """The common leading length of every leaf of `tree`.

    Raises:
        ValueError: if the tree has no leaves, a leaf is a scalar, or the lengths differ.
    """
    leaves = jax.tree_util.tree_leaves_with_path(tree)
    if not leaves:
        raise ValueError("the tree has no leaves, so no program axis")
    lengths = {}
    for path, leaf in leaves:
        shape = np.shape(leaf)
        if not shape:
            raise ValueError(f"leaf {jax.tree_util.keystr(path)} is a scalar: every leaf needs a program axis")
        lengths.setdefault(shape[0], jax.tree_util.keystr(path))
    if len(lengths) > 1:
        raise ValueError(f"leaves differ in their program axis: {lengths} (length: first leaf with it)")
    return next(iter(lengths))


def pad_to_multiple(tree: Any, n: int) -> tuple[Any, int]:
    """Pads axis 0 of every leaf to a multiple of `n` by repeating the last entry.

    Args:
        tree: leaves of shape (programs, ...), all with the same `programs` >= 1.
        n: the multiple, usually the device count.

    Returns:
        (the padded tree, the original length). Without padding needed the tree itself is
        returned, so nothing is copied.
    """
    if not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"n={n!r}: must be an integer >= 1")
    length = num_programs(tree)
    if length < 1:
        raise ValueError("the program axis is empty: nothing to pad from")
    extra = -length % n
    if not extra:
        return tree, length

    def pad(x):
        xp = np if isinstance(x, np.ndarray) else jnp
        return xp.concatenate([x, xp.repeat(x[-1:], extra, axis=0)], axis=0)

    return jax.tree.map(pad, tree), length


def unpad(tree: Any, length: int) -> Any:
    """The first `length` programs of every leaf (drops the padding of `pad_to_multiple`)."""
    return jax.tree.map(lambda x: x[:length], tree)


def _place(tree: Any, sharding: NamedSharding) -> Any:
    """`jax.device_put(tree, sharding)`, leaving leaves placed so as they are, and for several
    processes building global arrays from each process's whole host copy."""
    multi_process = jax.process_count() > 1

    def place(x):
        if isinstance(x, jax.core.Tracer):  # under jax.eval_shape or an outer jit
            return jax.device_put(x, sharding)
        if isinstance(x, jax.ShapeDtypeStruct):  # lowering on shapes alone
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
        if isinstance(x, jax.Array) and x.sharding == sharding:
            return x
        if multi_process and not (isinstance(x, jax.Array) and not x.is_fully_addressable):
            # Host data cannot be put on other processes' devices; every process builds the
            # global array from its own whole copy, keeping its addressable rows only.
            host = np.asarray(x)
            return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])
        return jax.device_put(x, sharding)  # a global array already: a reshard on the devices

    return jax.tree.map(place, tree)


def shard_programs(tree: Any, mesh: Mesh) -> Any:
    """Places every leaf with axis 0 split over `mesh` (`NamedSharding`, `PartitionSpec("programs")`).

    Leaves already placed so are returned as they are. With several processes every process
    must pass the same, whole values (as `train.Program` computes them: keys and variant ids from
    the config, or a restored checkpoint); each process then keeps only its devices' rows.

    Args:
        tree: leaves of shape (programs, ...); `programs` must be a multiple of the device count
            (see `pad_to_multiple`).
        mesh: a mesh from `make_mesh`.

    Returns:
        The tree of sharded `jax.Array`s.
    """
    length = num_programs(tree)
    if length % mesh.size:
        raise ValueError(f"{length} programs do not divide over {mesh.size} devices: pad_to_multiple first")
    return _place(tree, program_sharding(mesh))


LOOP_COMPILER_OPTIONS: Mapping[str, str] = {"xla_gpu_command_buffer_scheduling_mode": "CONCURRENT"}
"""XLA options for the training program (`jax.jit(..., compiler_options=...)`).

On a GPU each iteration of the training loop runs as a CUDA graph of a few hundred tiny kernels,
and XLA's default command-buffer scheduling (`LHS`) chains them one after another. The acting
half of a step (actor, env, sub-policies, user) and its DDPG update read the same parameters
and do not depend on each other, so `CONCURRENT` (the graph's edges from the kernels' real
data dependencies) lets them overlap. The CPU ignores the option; XLA checks the name and the
value at every compile, on the CPU too."""


def sharded_vmap(fn: Callable, mesh: Mesh, static_argnums: int | Sequence[int] = (),
                 compiler_options: Mapping[str, Any] | None = None, prng_kernel: bool | None = None) -> Callable:
    """`jax.jit(jax.vmap(fn))` with the mapped axis sharded over `mesh`.

    Every positional argument not in `static_argnums` is mapped over its leading (program)
    axis. Inside one compiled program the mapped arguments are padded to a multiple of
    `mesh.size` (repeating the last program), split over the devices, run through
    `jax.vmap(fn)`, and the outputs are returned without the padding. On a 1-device mesh this is
    `jax.jit(jax.vmap(fn))`.

    Outputs of a program count that divides the devices are sharded like the inputs, so a state
    carried from call to call stays where it is. Otherwise they are replicated (an array cannot
    be split unevenly), so each call ends with one all-gather of its outputs and every device
    holds every program's output; choose a program count that the device count divides to
    avoid both.

    Args:
        fn: a pure function of one program's arguments; static arguments are passed unmapped
            and must be hashable.
        mesh: a mesh from `make_mesh`.
        static_argnums: positions of compile-time arguments (as for `jax.jit`).
        compiler_options: XLA options for the compile (as for `jax.jit`), e.g.
            `LOOP_COMPILER_OPTIONS`.
        prng_kernel: how its `lower` lowers threefry on a GPU (`compilation.prng_lowering`;
            None: the process's setting). Kept as the function's `prng_kernel` attribute for
            those that lower its `placed` function themselves
            (`arbjax.run.training.compiled_program`).

    Returns:
        A function of the same arguments with (programs, ...) mapped inputs, returning
        (programs, ...) outputs; its `placed(args)` gives the `jax.jit` function it calls and
        the arguments placed for it. `jax.eval_shape` works on it (static arguments fixed, e.g. by a
        lambda).
    """
    static = (static_argnums,) if isinstance(static_argnums, int) else tuple(static_argnums)
    static = tuple(sorted(set(static)))
    split = program_sharding(mesh)
    whole = NamedSharding(mesh, PartitionSpec())

    def mapped_positions(args):
        return [i for i in range(len(args)) if i not in static]

    def with_mapped(args, positions, mapped):
        full = list(args)
        for i, x in zip(positions, mapped, strict=True):
            full[i] = x
        return full

    def padded_vmap(*args):
        positions = mapped_positions(args)
        padded, length = pad_to_multiple([args[i] for i in positions], mesh.size)
        padded = jax.lax.with_sharding_constraint(padded, split)
        out = jax.vmap(lambda *mapped: fn(*with_mapped(args, positions, mapped)))(*padded)
        return out if num_programs(padded) == length else unpad(out, length)

    options = dict(compiler_options) if compiler_options else None
    divisible = jax.jit(padded_vmap, static_argnums=static, out_shardings=split, compiler_options=options)
    uneven = jax.jit(padded_vmap, static_argnums=static, out_shardings=whole, compiler_options=options)

    def placed(args):
        positions = mapped_positions(args)
        mapped = [args[i] for i in positions]
        if num_programs(mapped) % mesh.size:
            return uneven, with_mapped(args, positions, _place(mapped, whole))
        return divisible, with_mapped(args, positions, shard_programs(mapped, mesh))

    @functools.wraps(fn)
    def call(*args):
        jitted, full = placed(args)
        return jitted(*full)

    def lower(*args, platforms: tuple[str, ...] | None = None):
        """The program for these arguments (arrays or `jax.ShapeDtypeStruct`s), lowered
        (`jax.stages.Lowered`), for `platforms` (default: the devices')."""
        jitted, full = placed(args)
        with compilation.prng_lowering(prng_kernel):
            return jitted.lower(*full) if platforms is None else jitted.trace(*full).lower(lowering_platforms=platforms)

    def bind(compiled):
        """`call` through an executable compiled from `lower(...)` (no static arguments)."""
        if static:
            raise ValueError("bind: a program with static arguments")
        return lambda *args: compiled(*placed(args)[1])

    call.lower, call.bind, call.placed, call.prng_kernel = lower, bind, placed, prng_kernel
    return call


def unshard(tree: Any) -> Any:
    """Every leaf whole, as numpy on the host (for checkpoints, metrics and plots); impure.

    With one process this is `jax.device_get`. With several, each leaf is gathered from all
    processes (`multihost_utils.process_allgather`), so every process holds the whole tree; this
    is a collective, so every process must call it.
    """
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    def gather(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(jax.device_get(x))

    return jax.tree.map(gather, tree)


def is_primary() -> bool:
    """True in process 0 (the only process of a one-host run): the one that writes files."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Waits until every process has reached the barrier `name`; nothing with one process; impure.

    Use it around files that process 0 alone writes and the others then read, e.g. a checkpoint
    folder that orbax fills from every process (orbax writes host arrays from process 0) and
    process 0 alone renames.
    """
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def _int_var(environ: Mapping[str, str], name: str) -> int:
    value = environ[name]
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{name}={value!r}: must be an integer") from None


def initialize_distributed_from_env(environ: Mapping[str, str] | None = None) -> bool:
    """Joins a multi-host run through `jax.distributed.initialize`, configured by env variables.

    Call it in every process before any other JAX call. Variables:

    - `ARBJAX_COORDINATOR`: `host:port` of process 0's coordinator service (any free port on
      the first host, reachable from the others), or `auto` to let JAX detect the cluster
      (SLURM, Open MPI, Kubernetes, TPU pods) and read everything else from it.
    - `ARBJAX_NUM_PROCESSES`: how many processes (usually one per host).
    - `ARBJAX_PROCESS_ID`: this process's rank in [0, ARBJAX_NUM_PROCESSES).
    - `ARBJAX_LOCAL_DEVICE_IDS` (optional): comma-separated local device ids this process uses,
      e.g. `0,1` (for several processes per host).

    None of them set: nothing happens (one process, all its local devices).

    Args:
        environ: the variables; `os.environ` if None.

    Returns:
        True if `jax.distributed.initialize` was called, False if nothing was set.

    Raises:
        ValueError: naming a missing or bad variable.
    """
    environ = os.environ if environ is None else environ
    names = (ENV_COORDINATOR, ENV_NUM_PROCESSES, ENV_PROCESS_ID, ENV_LOCAL_DEVICE_IDS)
    if not any(environ.get(name) for name in names):
        return False
    coordinator = environ.get(ENV_COORDINATOR, "")
    if coordinator == "auto":
        jax.distributed.initialize()
        return True
    missing = [name for name in names[:3] if not environ.get(name)]
    if missing:
        raise ValueError(f"multi-host run: {', '.join(missing)} not set (set all of "
                         f"{', '.join(names[:3])}, or none of them for one process)")
    if ":" not in coordinator:
        raise ValueError(f"{ENV_COORDINATOR}={coordinator!r}: must be host:port or auto")
    num_processes = _int_var(environ, ENV_NUM_PROCESSES)
    process_id = _int_var(environ, ENV_PROCESS_ID)
    if num_processes < 1:
        raise ValueError(f"{ENV_NUM_PROCESSES}={num_processes}: must be >= 1")
    if not 0 <= process_id < num_processes:
        raise ValueError(f"{ENV_PROCESS_ID}={process_id}: must be in [0, {num_processes})")
    local_device_ids = None
    if environ.get(ENV_LOCAL_DEVICE_IDS):
        text = environ[ENV_LOCAL_DEVICE_IDS]
        try:
            local_device_ids = [int(i) for i in text.split(",") if i.strip()]
        except ValueError:
            raise ValueError(f"{ENV_LOCAL_DEVICE_IDS}={text!r}: must be comma-separated integers") from None
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id, local_device_ids=local_device_ids)
    return True


__all__ = [
    "AXIS",
    "barrier",
    "initialize_distributed_from_env",
    "is_primary",
    "make_mesh",
    "num_programs",
    "pad_to_multiple",
    "program_sharding",
    "shard_programs",
    "sharded_vmap",
    "unpad",
    "unshard",
]
