"""Helpers the benchmark scripts share: timing, describing the device, recording the figures.

Not pure, by design: these read clocks, the host and the file system. Benchmarks are the shell
around the library's pure functions; time only jitted calls, after warm-up.

Typical use:

    seconds = time_fn(jitted, *args, repeats=10, warmup=2)
    table = markdown_table(["batch", "calls/s"], rows)
    print(table)
    append_results("My benchmark", command_line(), table)   # results/*.json, README.md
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

RESULTS_DIR = Path(__file__).resolve().with_name("results")

README_HEADER = """
# Benchmarks

Each script times one hot path and records its current figures in `results/<name>_<platform>.json`
(command, device, commit, date), from which this page is regenerated; nothing here is edited by
hand, and earlier figures live in git. Compare figures only within one table: the machines are
shared, so every ratio is measured side by side in one run.

| script | measures |
|---|---|
| `compile_time.py` | the main job's programs: HLO ops for the CPU and for CUDA, cold and warm compile seconds |
| `pipeline.py` | the paper preset end to end, stage by stage, compile included |
| `train_throughput.py` | environment steps a second with DDPG updates, 1 / 12 / 256 seeds; compile cold and warm |
| `vs_sb3.py` | Stable-Baselines3's DDPG against arbjax's on the same task, compile and pretraining counted |
| `env_throughput.py` | environment steps a second against batch size: arbjax, plain MJX, MuJoCo's C loop |
| `eval_throughput.py` | the evaluation program: compile time, rollouts a second |
| `vonmises_throughput.py` | decision-point tests a second, both methods |
| `rrt_dataset_throughput.py` | planned trajectories a second, batched against a sequential SciPy baseline |
| `scaling.py` | weak and strong scaling over devices |
| `teleop_load.py` | the teleop server under 140 slow bodies, 400 drip-fed connections and 50 clients |
| `opt_level.py` | the main job's programs at XLA's backend optimisation levels: compile seconds against run seconds |
| `chunk_prng_lowering.py` | the paper preset's training chunk compiled cold with JAX's one-kernel threefry and without it, one process per form (a line per run, no table) |
| `kernel_sources.py` | a preset's programs compiled: their kernels grouped by the JAX function they come from, the PRNG's share (lines, no table) |
| `startup_split.py` | a fresh process's imports and backend start, one after the other or side by side (a line per run, no table) |
| `repeat_run.py` | the README's Python example run again in one process: programs kept in memory, or read back from the disk caches (a line per run, no table) |
| `training_loop.py` | the main job's training loop chunk by chunk, with its checkpoints and without |
| `step_gap.py` | the main job's training chunk against `train_throughput.py`'s, with a 20,000- and a 50,000-transition buffer: ms per episode |
| `setup_memory.py` | the set-up program's memory (XLA's analysis) against its pretraining episodes and buffer: bytes a pretraining state and a transition add, beside the figures the memory check counts |
| `training_memory.py` | the main job's peak resident memory against its replay buffer, checkpoint writes overlapping its chunks: the copies of the buffers it holds, beside those the memory check counts |
| `threefry_lowering.py` | the cpu preset's programs compiled with JAX's rolled (CPU) and unrolled threefry lowering: seconds, and whether the bits agree |
| `executable_load.py` | a new process reading the training chunk's executable back from the persistent cache, and with `--perf` where that time goes (lines, no table) |
| `gpu_figures.sh`, `gpu_side_by_side.sh`, `gpu_xla_flags.sh` | the GPU figures of docs/performance.md in one lent call; the main job of a base commit against this tree's on one GPU; the paper preset's compiles and main job under XLA flag variants |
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
    """Record a benchmark's current figures: `results/<title>_<platform>.json` (title, command,
    device, commit, date, JAX, the table and notes), replacing that benchmark's last record on
    this platform, then regenerate `benchmarks/README.md` from every record.

    Args:
        title: the benchmark's name (its README section).
        command: the command that produced the figures, e.g. `command_line()`.
        table_markdown: the figures, e.g. from `markdown_table`.
        notes: optional Markdown paragraph(s) after the table.
        path: the results folder; `benchmarks/results` if None.

    Returns:
        The JSON file written.
    """
    import json
    import re

    import jaxlib

    folder = RESULTS_DIR if path is None else Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    platform_name = jax.devices()[0].platform
    slug = re.sub(r"[^a-z0-9]+", "_", title.lower()).strip("_")
    record = {"title": title, "command": command, "device": device_description(), "commit": commit(),
              "date": utc_date(), "jax": f"{jax.__version__} (jaxlib {jaxlib.__version__})",
              "python": platform.python_version(), "table": table_markdown.strip(), "notes": (notes or "").strip()}
    out = folder / f"{slug}_{platform_name}.json"
    out.write_text(json.dumps(record, indent=2) + "\n")
    write_readme(folder)
    return out


def write_readme(folder: Path | None = None) -> Path:
    """`benchmarks/README.md`: the list of benchmarks, then one section per record in `folder`."""
    import json

    folder = RESULTS_DIR if folder is None else folder
    parts = [README_HEADER.strip(), ""]
    for path in sorted(folder.glob("*.json")):
        r = json.loads(path.read_text())
        parts += [f"## {r['title']}", "", f"- Command: `{r['command']}`", f"- Device: {r['device']}",
                  f"- Commit: {r['commit']}, {r['date']}; JAX {r['jax']}", "", r["table"], ""]
        if r.get("notes"):
            parts += [r["notes"], ""]
    out = folder.parent / "README.md"
    out.write_text("\n".join(parts).rstrip() + "\n")
    return out
