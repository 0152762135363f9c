"""Programs kept as `jax.export` artifacts beside the compilation cache, so a warm start neither
traces nor lowers them.

The persistent compilation cache (`arbjax.compilation`) keys an executable by the lowered
program, so even a warm run traces and lowers every program before it can look it up: seconds
per program. `compile_exported` keeps the lowered program itself (`jax.export`, StableHLO) in
`cache_dir()/exported`, keyed by everything it is made from: the caller's key (the run's config
and what else the program closes over), the arguments' shapes, the digest of arbjax's own files
(code, model, packaged sub-policies), JAX's version, the backend and the JAX settings that change
a lowering. A warm start reads it back (milliseconds), lowers a call of it (a fraction of a
second) and loads the executable from the compilation cache. Within one process a program asked
for again (a second run from Python, with the same config) is the one compiled before, kept in
memory (`_KEPT`, the last `KEEP` programs): not read back again.

Used on one device in one process (the CPU default and one GPU); a sharded program, a missing
serialiser (the `flatbuffers` package) or a cache turned off compiles as before. The exported
program is the jitted one's (flattened arguments and outputs); tests/test_evaluate.py checks
that its outputs are bitwise the jitted program's.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pathlib
import pickle
import sys
import threading
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from arbjax import compilation

_PACKAGE = pathlib.Path(__file__).resolve().parents[1]
_SETTINGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_threefry_partitionable",
             "jax_threefry_gpu_kernel_lowering", "jax_default_prng_impl")


@functools.cache
def package_digest() -> str:
    """sha256 of every file of the arbjax package (its path and bytes)."""
    h = hashlib.sha256()
    for f in sorted(p for p in _PACKAGE.rglob("*") if p.is_file() and "__pycache__" not in p.parts):
        h.update(str(f.relative_to(_PACKAGE)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def env_key(arb_env) -> tuple:
    """What an `ArbitrationEnv` puts into a program, repr-stable across processes: the scene's
    config, the sub-policy (settings and a digest of its parameters) and every other option the
    task holds (each public attribute, by name), so that a new option of the task keys its
    programs without being named here."""
    policy = arb_env.subpolicy
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(policy.params):
        h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    options = tuple((name, repr(value)) for name, value in sorted(vars(arb_env).items())
                    if not name.startswith("_") and name not in ("env", "subpolicy"))
    return (repr(arb_env.env.config), repr(policy.config), h.hexdigest(), options)


KEEP = 8  # programs kept in memory, newest last
_KEPT: dict[Any, Callable] = {}
_KEPT_LOCK = threading.Lock()


def forget() -> None:
    """Drops the programs kept in memory: the next `compile_exported` of each reads it back from
    the caches on disk, as a fresh process would (a benchmark's warm row)."""
    with _KEPT_LOCK:
        _KEPT.clear()


def usable() -> bool:
    """Whether programs can be kept: a persistent cache in use, one device, one process, and
    JAX's serialiser importable."""
    if not jax.config.jax_compilation_cache_dir or jax.process_count() > 1 or jax.device_count() > 1:
        return False
    try:
        import flatbuffers  # noqa: F401  (jax.export's serialiser)
    except ImportError:
        return False
    return True


def _artifact(label: str, key: Any, leaves: list) -> pathlib.Path:
    device = jax.devices()[0]
    parts = (label, repr(key), [(np.shape(x), str(x.dtype)) for x in leaves], package_digest(), jax.__version__,
             device.platform, device.device_kind, [(s, repr(getattr(jax.config, s, None))) for s in _SETTINGS])
    digest = hashlib.sha256(repr(parts).encode()).hexdigest()[:32]
    name = "".join(c if c.isalnum() else "-" for c in label)[:40]
    return folder() / f"{name}-{digest}.bin"


def folder() -> pathlib.Path:
    """Where the programs are kept: `exported/` in the compilation cache's folder."""
    return pathlib.Path(jax.config.jax_compilation_cache_dir) / "exported"


def _export(jitted, in_tree, shapes):
    out_tree = []
    # The function `jax.jit` wraps: its compile options are given to the call's jit instead (a
    # nested jit may not have any), and its shardings are those of the one device.
    fn = getattr(jitted, "__wrapped__", jitted)

    def flat(*xs):
        leaves, tree = jax.tree_util.tree_flatten(fn(*jax.tree_util.tree_unflatten(in_tree, xs)))
        out_tree.append(tree)
        return leaves

    exported = jax.export.export(jax.jit(flat))(*shapes)
    # The output structure as a pytree of leaf numbers (arbjax's own node types pickle; JAX's
    # serialiser knows only its built-in ones).
    return exported, jax.tree_util.tree_unflatten(out_tree[0], list(range(out_tree[0].num_leaves)))


def _read(path: pathlib.Path):
    """(exported, example) of a kept artifact, or None where there is none or it is damaged."""
    if not path.is_file():
        return None
    try:
        blob, example = pickle.loads(path.read_bytes())
        return jax.export.deserialize(blob), example
    except Exception:  # noqa: BLE001 - a damaged or foreign file: export again
        return None


def _load_or_export(path: pathlib.Path, jitted, in_tree, shapes):
    found = _read(path)
    if found is not None:
        return found
    exported, example = _export(jitted, in_tree, shapes)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_bytes(pickle.dumps((exported.serialize(), example)))
    os.replace(tmp, path)
    return exported, example


def output_shapes(label: str, args: tuple, key: Any) -> Any | None:
    """The outputs' shapes and dtypes (a pytree of `jax.ShapeDtypeStruct`s) of the program that
    `compile_exported(label, ..., args, key)` keeps, read from its artifact, nothing traced; None
    where none is kept (a cold start) or programs are not kept here."""
    if not usable():
        return None
    found = _read(_artifact(label, key, jax.tree_util.tree_leaves(args)))
    if found is None:
        return None
    exported, example = found
    avals = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in exported.out_avals]
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(example), avals)


def compile_exported(label: str, jitted: Callable, args: tuple, key: Any,
                     compiler_options: dict[str, Any] | None = None, out=None) -> Callable:
    """`jitted` (a `jax.jit` function) compiled for `args` (arrays or `jax.ShapeDtypeStruct`s),
    saying so as `compilation.compile_program` does; returns a function of arguments shaped as
    `args`. `key`: a repr-stable value naming everything `jitted` closes over (e.g. the run's
    config and its sub-policy's digest). Through a kept `jax.export` artifact where `usable()`."""
    leaves, in_tree = jax.tree_util.tree_flatten(args)
    if not usable():
        compiled = compilation.compile_program(label, lambda: jitted.lower(*args), out=out)
        return compiled
    shapes = [jax.ShapeDtypeStruct(np.shape(x), x.dtype) for x in leaves]
    path = _artifact(label, key, leaves)
    kept_as = (path, repr(sorted((compiler_options or {}).items())), str(in_tree))
    with _KEPT_LOCK:
        kept = _KEPT.pop(kept_as, None)
        if kept is not None:
            _KEPT[kept_as] = kept  # the newest again
    if kept is not None:
        print(f"compiling the {label} ... done in 0.0 s (compiled before in this process)",
              file=out if out is not None else sys.stdout, flush=True)
        return kept
    found = {}

    def lower():
        exported, example = _load_or_export(path, jitted, in_tree, shapes)
        found["out_tree"] = jax.tree_util.tree_structure(example)
        return jax.jit(exported.call, compiler_options=compiler_options).lower(*shapes)

    compiled = compilation.compile_program(label, lower, out=out if out is not None else sys.stdout)
    out_tree = found["out_tree"]

    def call(*call_args):
        return jax.tree_util.tree_unflatten(out_tree, compiled(*jax.tree_util.tree_leaves(call_args)))

    with _KEPT_LOCK:
        _KEPT[kept_as] = call
        while len(_KEPT) > KEEP:
            _KEPT.pop(next(iter(_KEPT)))
    return call
