"""Helpers the benchmark scripts share: timing, describing the device, appending to RESULTS.md.

Not pure, by design: these read clocks, the host and the file system. Benchmarks are the shell
around the library's pure functions; time only jitted calls, after warm-up.

Typical use:

    seconds = time_fn(jitted, *args, repeats=10, warmup=2)
    table = markdown_table(["batch", "calls/s"], rows)
    print(table)
    append_results("My benchmark", command_line(), table)
"""

from __future__ import annotations

import datetime
import os
import platform
import shlex
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax

RESULTS_PATH = Path(__file__).resolve().with_name("RESULTS.md")

_RESULTS_HEADER = """# Benchmark results

Each section below was appended by a script in `benchmarks/`; it records the command that
produced it, the device, the JAX version and the date (UTC). Compare figures only between rows
of the same device.
"""


def _cpu_model() -> str:
    """The host CPU's model name, from /proc/cpuinfo where there is one."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _usable_cores() -> int:
    """Cores this process may run on (the affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def device_description(device: jax.Device | None = None) -> str:
    """One line naming the device JAX computes on, e.g. 'NVIDIA H100 80GB HBM3 (gpu) x1'.

    For CPU the host's model name and usable core count are added, since `device_kind` is just
    'cpu' there.

    Args:
        device: the device to describe; `jax.devices()[0]` if None.

    Returns:
        '<device_kind> (<platform>) x<count of devices of that platform>[, <cpu model>, <n> cores]'.
    """
    device = jax.devices()[0] if device is None else device
    count = len(jax.devices(device.platform))
    text = f"{device.device_kind} ({device.platform}) x{count}"
    if device.platform == "cpu":
        text += f", {_cpu_model()}, {_usable_cores()} cores"
    return text


def time_fn(fn: Callable, *args, repeats: int = 10, warmup: int = 2, **kwargs) -> float:
    """Median wall-clock seconds of `fn(*args, **kwargs)`, waiting for its result each time.

    The first `warmup` calls are run and not timed, so compilation and first-touch allocation
    are left out (pass a jitted `fn`; one warm-up call compiles it). Each timed call ends with
    `jax.block_until_ready` on the whole output pytree, since JAX dispatches asynchronously
    and would otherwise time only the dispatch.

    Args:
        fn: the function to time, usually `jax.jit`-ed.
        *args: its positional arguments (already on the device, so no transfer is timed).
        repeats: number of timed calls, >= 1.
        warmup: number of untimed calls before them, >= 0.
        **kwargs: its keyword arguments.

    Returns:
        The median over the `repeats` timed calls, in seconds.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats!r}")
    if warmup < 0:
        raise ValueError(f"warmup must be >= 0, got {warmup!r}")
    for _ in range(warmup):
        jax.block_until_ready(fn(*args, **kwargs))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args, **kwargs))
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def format_rate(per_second: float) -> str:
    """A rate with an SI suffix and three significant digits: 1.23e8 -> '123M'."""
    for scale, suffix in ((1e12, "T"), (1e9, "G"), (1e6, "M"), (1e3, "K")):
        if per_second >= scale:
            return f"{per_second / scale:.3g}{suffix}"
    return f"{per_second:.3g}"


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A GitHub-flavoured Markdown table; cells are formatted with str().

    Args:
        headers: column titles.
        rows: one sequence of cells per row, each as long as `headers`.

    Returns:
        The table, lines joined by newlines, without a trailing newline.
    """
    for row in rows:
        if len(row) != len(headers):
            raise ValueError(f"row {row!r} has {len(row)} cells, expected {len(headers)}")
    lines = [
        "| " + " | ".join(str(h) for h in headers) + " |",
        "| " + " | ".join("---" for _ in headers) + " |",
    ]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def command_line() -> str:
    """The command that started this process, as 'python <script> <args>', script path relative
    to the current directory where it lies below it."""
    script = Path(sys.argv[0])
    try:
        script = script.resolve().relative_to(Path.cwd())
    except ValueError:
        pass
    return shlex.join(["python", str(script), *sys.argv[1:]])


def commit() -> str:
    """The checkout's short commit, with "+changes" if the tracked files differ from it."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "diff", "--quiet", "HEAD", "--", "arbjax", "benchmarks"], cwd=root).returncode
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+changes" if dirty else "")


def utc_date() -> str:
    """Now, as 'YYYY-MM-DD HH:MM UTC'."""
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")


def environment_lines() -> list[str]:
    """Markdown bullet lines: device, JAX and Python versions, date (UTC)."""
    import jaxlib

    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    return [
        f"- Device: {device_description()}",
        f"- JAX: {jax.__version__} (jaxlib {jaxlib.__version__}), Python {platform.python_version()}",
        f"- Date: {now}",
    ]


def append_results(
    title: str,
    command: str,
    table_markdown: str,
    notes: str | None = None,
    path: str | os.PathLike | None = None,
) -> Path:
    """Append a section with a benchmark's figures to RESULTS.md (creating it if needed).

    The section is written in one call, so sections of scripts run one after the other never
    interleave.

    Args:
        title: the section heading (a '## ' heading).
        command: the command that produced the figures, e.g. `command_line()`.
        table_markdown: the figures, e.g. from `markdown_table`.
        notes: optional Markdown paragraph(s) after the table.
        path: the file; `benchmarks/RESULTS.md` if None.

    Returns:
        The path written.
    """
    path = RESULTS_PATH if path is None else Path(path)
    parts = [f"\n## {title}\n", f"- Command: `{command}`", *environment_lines(), "", table_markdown]
    if notes:
        parts += ["", notes.strip()]
    section = "\n".join(parts) + "\n"
    if not path.exists():
        section = _RESULTS_HEADER + section
    with open(path, "a", encoding="utf-8") as results:
        results.write(section)
    return path
