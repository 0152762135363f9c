"""How long a new process takes to read the main job's training chunk back from the persistent
compilation cache, and (with Linux `perf`) where that time goes.

    python benchmarks/executable_load.py                  # the cpu preset: fill a cache, then time reads
    python benchmarks/executable_load.py --perf           # and sample one read with `perf record`

The chunk is lowered first in each reading process (not timed; the main job itself reads a kept
`jax.export` artifact instead of lowering, `arbjax.run.exported`); only `compile()`, which finds
the executable in the cache and deserialises it, is timed. Prints its figures; writes no table.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _child(mode: str, cache: str, preset: str, signal_dir: str | None) -> None:
    import jax

    from arbjax import compilation, train

    compilation.configure()
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    lowered = train.lower_main_job(train.Program(train.PRESETS[preset]))["training chunk"]
    if signal_dir is not None:  # the parent attaches `perf` to this process, then says go
        ready = pathlib.Path(signal_dir, "ready")
        ready.with_suffix(".tmp").write_text(str(os.getpid()))
        ready.with_suffix(".tmp").replace(ready)  # whole, or not there
        while not pathlib.Path(signal_dir, "go").exists():
            time.sleep(0.01)
    start = time.perf_counter()
    compilation.compile_lowered(lowered)
    print(f"{mode} {time.perf_counter() - start:.3f}", flush=True)
    if signal_dir is not None:
        while not pathlib.Path(signal_dir, "done").exists():  # until perf has stopped
            time.sleep(0.01)


def _run_child(mode: str, cache: str, preset: str, signal_dir: str | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, __file__, "--child", mode, "--cache", cache, "--preset", preset]
                            + (["--signal-dir", signal_dir] if signal_dir else []),
                            cwd=ROOT, stdout=subprocess.PIPE, text=True)


def _perf_read(cache: str, preset: str, seconds: float) -> str:
    """One more read, sampled by `perf record` from 0.3 s before it starts for `seconds`."""
    if shutil.which("perf") is None:
        return "no `perf` on this machine: the read was not sampled"
    signals = tempfile.mkdtemp(prefix="arbjax-load-perf-")
    data = pathlib.Path(signals, "perf.data")
    child = _run_child("read (perf)", cache, preset, signals)
    try:
        while not pathlib.Path(signals, "ready").exists():
            if child.poll() is not None:
                return f"the reading process ended ({child.returncode}) before its read"
            time.sleep(0.05)
        pid = pathlib.Path(signals, "ready").read_text()
        perf = subprocess.Popen(["perf", "record", "-F", "3999", "-g", "-p", pid, "-o", str(data), "--",
                                 "sleep", str(seconds)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(0.3)  # perf attached
        pathlib.Path(signals, "go").write_text("")
        perf.wait()
    finally:  # the child never waits on a signal that will not come
        pathlib.Path(signals, "go").write_text("")
        pathlib.Path(signals, "done").write_text("")
    out = child.communicate()[0].strip()
    report = subprocess.run(["perf", "report", "-i", str(data), "--no-children", "--sort", "dso", "-g", "none",
                             "--stdio"], capture_output=True, text=True).stdout
    shares = [line.strip() for line in report.splitlines() if line.strip() and not line.startswith("#")]
    return out + "\nperf samples by library (the read's window):\n  " + "\n  ".join(shares[:8])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--reads", type=int, default=3, help="fresh processes that read the executable back")
    parser.add_argument("--perf", action="store_true", help="sample one more read with `perf record`")
    parser.add_argument("--perf-seconds", type=float, default=1.6,
                        help="perf's window, from 0.3 s before the read starts")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--cache", help=argparse.SUPPRESS)
    parser.add_argument("--signal-dir", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        _child(args.child, args.cache, args.preset, args.signal_dir)
        return 0
    cache = tempfile.mkdtemp(prefix="arbjax-load-cache-")
    print(_run_child("compile (cold, fills the cache)", cache, args.preset).communicate()[0].strip())
    for _ in range(args.reads):
        print(_run_child("read", cache, args.preset).communicate()[0].strip())
    if args.perf:
        print(_perf_read(cache, args.preset, args.perf_seconds))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
