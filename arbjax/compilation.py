"""Compiling the programs: the persistent compilation cache and what the CLIs say meanwhile.

Compile time, not step time, is what a user of the main job waits for: the paper preset's
12-seed training runs in well under a second once compiled, and its programs take from
seconds (CPU) to minutes (GPU) to compile. So every CLI

- keeps XLA's executables in a persistent cache in the user's cache folder (`cache_dir`:
  `$ARBJAX_CACHE_DIR`, else `$XDG_CACHE_HOME/arbjax/jax`, else `~/.cache/arbjax/jax`), so the
  second run of a preset loads them instead of compiling (`--no-compile-cache` opts out);
- compiles each program ahead of its first call and says so, in one line once it is done:
  ``compiling the training program ... done in 12.3 s (cached next time)``, or ``... (from the
  cache)``; the main job's and the evaluation's programs go through `arbjax.run.exported`, which
  keeps the lowered program too, so that a warm start loads it instead of tracing and lowering
  it first;
- compiles the programs that do not need each other's results at the same time (`ahead`: XLA
  compiles outside Python's lock), so the main job's cold start waits for its longest compile
  rather than for the sum of them;
- compiles the programs that run the networks with `COMPILER_OPTIONS` (`compile_program`,
  `jit`): on a GPU, matrix products go to cuBLAS rather than to Triton kernels tuned at compile
  time, unless `XLA_FLAGS` says otherwise (the CPU ignores the option);
- lowers JAX's threefry PRNG on GPUs to its one-kernel form (`jax_threefry_gpu_kernel_lowering`,
  the same bits) instead of the rounds unrolled into XLA ops: the CPU's lowering is a loop, so
  without it a GPU compiles 10-40% more ops than the CPU for the same program
  (`tests/test_compile_size.py` pins both). The training chunk is the exception
  (`prng_lowering(kernel=False)`): it runs the draws of every step of every episode, and there the
  kernel, a launch of its own for each draw that XLA cannot fuse, makes a GPU step about half as
  slow again (docs/performance.md, "The training loop and its checkpoints").
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import os
import pathlib
import re
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import jax

_HIT, _MISS = "/jax/compilation_cache/cache_hits", "/jax/compilation_cache/cache_misses"
_BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"
_local = threading.local()  # each thread's cache hits and misses (its compiles' own)
_listening = False
_pool: concurrent.futures.ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def cache_dir() -> pathlib.Path:
    """The persistent cache's folder (module docstring)."""
    if os.environ.get("ARBJAX_CACHE_DIR"):
        return pathlib.Path(os.environ["ARBJAX_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(base) / "arbjax" / "jax"


def _counts() -> dict[str, int]:
    if not hasattr(_local, "counts"):
        _local.counts = {_HIT: 0, _MISS: 0}
    return _local.counts


def _listen(event: str, **_: Any) -> None:
    if event in (_HIT, _MISS):  # JAX records them in the thread that compiles
        _counts()[event] += 1


def configure() -> None:
    """The compile settings every program of arbjax is built with (module docstring)."""
    jax.config.update("jax_threefry_gpu_kernel_lowering", True)


def prng_lowering(kernel: bool | None) -> contextlib.AbstractContextManager:
    """Within it, in this thread, programs lower JAX's threefry on GPUs as one kernel a draw
    (`kernel=True`, `configure()`'s setting: fewer ops to compile) or as the hash's rounds in
    XLA ops that fuse with the work around them (`kernel=False`, JAX's default: faster to run);
    `None` leaves the process's setting. The CPU's lowering is the same either way. A program's
    persistent-cache key holds the setting, so the two forms of a program are kept apart."""
    from jax._src import config as jax_config  # the flag's thread-local context; JAX has no public one

    state = getattr(jax_config, "threefry_gpu_kernel_lowering", None)
    if kernel is None or state is None:  # a JAX without the flag lowers threefry its own way
        return contextlib.nullcontext()
    return state(kernel)


COMPILER_OPTIONS: dict[str, Any] = {"xla_gpu_enable_triton_gemm": False}
"""XLA options the programs that run the networks are compiled with, beside a program's own:
the ones `compile_program` compiles ahead (the main job's, the evaluation's) and the ones made
with `jit` (the rest). An option that `XLA_FLAGS` names is left to `XLA_FLAGS` (`options`).

The networks' matrix products are small (a batch of 128 rows through layers of 16-128 units).
With Triton GEMM fusions on, XLA's GPU compiler tunes a Triton kernel for each of them at every
cold compile, and that search is most of a cold compile; cuBLAS runs them instead (the figures:
docs/performance.md, `benchmarks/gpu_xla_flags.sh`). The CPU ignores the option: its programs,
and their results, are the same bit for bit (`tests/test_sharding.py`)."""


def options() -> dict[str, Any]:
    """`COMPILER_OPTIONS` less those that `$XLA_FLAGS` sets: the user's flag wins (XLA applies
    a compile's options over its flags)."""
    flags = os.environ.get("XLA_FLAGS", "")
    return {k: v for k, v in COMPILER_OPTIONS.items() if not re.search(rf"--{re.escape(k)}(=|\s|$)", flags)}


def compile_lowered(lowered: Any) -> Any:
    """`lowered.compile()` with `options()` added to the program's own options."""
    return lowered.compile(options())


def jit(fn: Callable[..., Any], **kwargs: Any) -> Any:
    """`jax.jit(fn, **kwargs)` compiled with `options()` beside `kwargs`' own
    `compiler_options`, for the programs that are called rather than compiled ahead through
    `compile_program`: the teleop server's, the gym adapter's, the figures' mixtures and the
    drawing's rollout, the evaluation's recorded rollouts, the RRT data's, and the sub-policy's
    data and training. Called at the top level only: JAX refuses compiler options on a function
    traced inside another (`sharding.sharded_vmap`'s are traced so, and go through
    `compile_program` instead)."""
    own = kwargs.pop("compiler_options", None) or {}
    return jax.jit(fn, compiler_options={**options(), **own}, **kwargs)


MIN_CACHED_COMPILE_S = 0.1  # compiles shorter than this are not written to the persistent cache


def enable_cache(enabled: bool = True) -> pathlib.Path | None:
    """Turns the persistent cache on in `cache_dir()` unless this process already set one (a
    pytest run's, or JAX_COMPILATION_CACHE_DIR); returns the folder in use, or None.

    Raises ValueError naming the folder if it cannot be created.
    """
    global _listening
    configure()
    if not _listening:
        jax.monitoring.register_event_listener(_listen)
        _listening = True
    if not enabled:
        return None
    current = jax.config.jax_compilation_cache_dir
    if current:
        return pathlib.Path(current)
    path = cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"compilation cache {path}: cannot create it ({err.strerror}); set ARBJAX_CACHE_DIR "
                         "or pass --no-compile-cache") from None
    jax.config.update("jax_compilation_cache_dir", str(path))
    # Small programs too (the evaluation's episode keys and decision-point mixtures compile in
    # 0.2-0.4 s on a CPU, longer on a GPU; read back they take milliseconds).
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_CACHED_COMPILE_S)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


@contextlib.contextmanager
def counting_compiles() -> Iterator[list[str]]:
    """Yields a list that collects the name of every XLA program compiled meanwhile, in this
    process, loads from the persistent cache included (JAX's backend-compile event, the one
    JAX_LOG_COMPILES logs as "Finished XLA compilation"); an eager op counts as one program."""
    names: list[str] = []

    def listen(event: str, duration: float, **kwargs: Any) -> None:
        if event == _BACKEND_COMPILE:
            names.append(str(kwargs.get("fun_name", "?")))

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield names
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def compile_program(label: str, lower: Callable[[], Any], out=None) -> Any:
    """Compiles `lower()` (a `jax.stages.Lowered`), saying on `out` (default: the current
    `sys.stdout`) what it does and how long it took.

    Returns the compiled executable.
    """
    out = sys.stdout if out is None else out
    before = dict(_counts())
    start = time.perf_counter()
    compiled = compile_lowered(lower())
    seconds = time.perf_counter() - start
    hits, misses = _counts()[_HIT] - before[_HIT], _counts()[_MISS] - before[_MISS]
    if hits and not misses:
        how = " (from the cache)"
    elif jax.config.jax_compilation_cache_dir and seconds >= jax.config.jax_persistent_cache_min_compile_time_secs:
        how = " (cached next time)"
    else:
        how = ""
    print(f"compiling the {label} ... done in {seconds:.1f} s{how}", file=out, flush=True)
    return compiled


def workers() -> int:
    """How many compiles `ahead` runs at once: one for every two of this process's cores (one
    XLA compile keeps more than a core busy), at least one, at most 4."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(4, cores // 2))


def ahead(fn: Callable[..., Any], *args: Any) -> concurrent.futures.Future:
    """`fn(*args)` (a compile: `compile_program`, `arbjax.run.exported.compile_exported`) in a
    worker thread, begun now or once one of the `workers()` is free; `.result()` waits for it and
    returns what it returned (or raises what it raised). The calling thread's own compile runs
    beside them."""
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = concurrent.futures.ThreadPoolExecutor(workers(), thread_name_prefix="arbjax-compile")
    return _pool.submit(fn, *args)
