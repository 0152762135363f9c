"""The main job's peak memory against its replay buffer: the copies of the buffers a run holds,
which `arbjax.run.memory`'s check counts.

`python -m arbjax.train` runs without its evaluation at a small buffer and at larger ones, with
`--checkpoint-interval 0`, so that checkpoint writes overlap training chunks as they do in a
long run. The peak resident memory of each run (the kernel's `ru_maxrss` of that child) above the
small buffer's, over the bytes of the buffers themselves (the set-up program's state shapes),
is the copies this machine's memory held at once: on a CPU every copy; on an accelerator the
copies a checkpoint reads back. Each size runs once untimed first, so that every measured run
reads its programs from the compilation cache.

    python benchmarks/training_memory.py                        # the cpu preset, 1M and 2M transitions
    python benchmarks/training_memory.py --preset paper --buffers 1000000 1500000

It prints the table and records it (`benchmarks/results/`, `benchmarks/README.md`).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import re
import subprocess
import sys
import tempfile
import time

# Shapes alone are read here: this process must not take the accelerator's memory from the runs
# it measures, as JAX's default preallocation of most of a GPU's would.
os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _common  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

import arbjax  # noqa: E402
from arbjax.run import memory  # noqa: E402
from arbjax.run.program import Program  # noqa: E402


def peak_bytes(preset: str, buffer_size: int, episodes: int, chunk: int, folder: str) -> tuple[int, float, str]:
    """(peak resident bytes, wall seconds, the platform it trained on) of one main job without
    its evaluation."""
    command = [sys.executable, "-m", "arbjax.train", "--preset", preset, "--buffer-size", str(buffer_size),
               "--episodes", str(episodes), "--chunk", str(chunk), "--checkpoint-interval", "0", "--no-eval",
               "--run", folder]
    env = {k: v for k, v in os.environ.items() if k != "XLA_PYTHON_CLIENT_PREALLOCATE"}
    start = time.perf_counter()
    with open(f"{folder}.log", "w+b") as log:
        child = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env)
        _, status, usage = os.wait4(child.pid, 0)
        log.seek(0)
        output = log.read().decode(errors="replace")
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(command)} exited {os.waitstatus_to_exitcode(status)}:\n{output[-4000:]}")
    platform = re.search(r"agents on \d+ (\w+) device", output)
    return usage.ru_maxrss * 1024, time.perf_counter() - start, platform.group(1) if platform else "?"


def buffer_bytes(config) -> int:
    """Bytes of every agent's replay buffer: the set-up program's state shapes."""
    leaves = jax.tree_util.tree_leaves(Program(config).state_shape().buffer)
    return sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in leaves)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu", choices=tuple(arbjax.PRESETS))
    parser.add_argument("--buffers", type=int, nargs="+", default=[1_000_000, 2_000_000],
                        help="buffer sizes (transitions) measured against the small one")
    parser.add_argument("--small", type=int, default=20_000, help="the buffer size whose peak is the baseline")
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--chunk", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=2,
                        help="runs of each larger buffer (whether a write overlaps a chunk varies from run to run)")
    parser.add_argument("--no-append", action="store_true", help="print the table without recording it")
    args = parser.parse_args(argv)
    base = arbjax.PRESETS[args.preset]
    agents = base.seeds * len(base.variants)
    rows, small = [], None
    with tempfile.TemporaryDirectory() as folder:
        for size in [args.small, *args.buffers]:
            held = buffer_bytes(base.replace(ddpg=base.ddpg.replace(buffer_size=size)))
            # An untimed first run compiles this size's programs (a compile's own memory is not
            # the run's), then every measured run reads them from the compilation cache.
            peak_bytes(args.preset, size, args.episodes, args.chunk, f"{folder}/compile_{size}")
            runs = [peak_bytes(args.preset, size, args.episodes, args.chunk, f"{folder}/run_{size}_{i}")
                    for i in range(1 if small is None else args.repeats)]
            platform = runs[0][2]
            if small is None:
                small, copies = (runs[0][0], held), "-"
            else:
                copies = [(peak - small[0]) / (held - small[1]) for peak, _, _ in runs]
                copies = f"{min(copies):.2f}-{max(copies):.2f}"
            rows.append([f"{size:,}", f"{held / 2**30:.2f}", f"{max(r[0] for r in runs) / 2**30:.2f}",
                         f"{max(r[1] for r in runs):.1f}", len(runs), copies])
            print(rows[-1], flush=True)
    per_transition = buffer_bytes(base) / (base.ddpg.buffer_size * agents)
    on_cpu = platform == "cpu"
    counted = (memory.TRAINING_BUFFER_COPIES + memory.CPU_CHECKPOINT_COPIES) if on_cpu else memory.CHECKPOINT_HOST_COPIES
    table = _common.markdown_table(
        ["buffer (transitions)", "buffers (GiB)", "peak resident (GiB, the most)", "wall (s, the most)", "runs",
         "copies held here (the runs' least-most)"], rows)
    notes = (f"{args.preset} preset, {agents} agents, {args.episodes} episodes in chunks of {args.chunk}, a checkpoint "
             f"offered after every chunk (`--checkpoint-interval 0`), no evaluation. Buffers: the set-up program's "
             f"state shapes ({per_transition:.0f} B a transition and agent; the check counts "
             f"{memory.REPLAY_BYTES_PER_TRANSITION} B). Peak resident: `ru_maxrss` of the run. Copies held here: the "
             f"peak above the {args.small:,}-transition run's over the buffers' growth. `arbjax.run.memory` counts "
             f"{counted} copies in this machine's memory on this backend ({platform}).")
    print(table)
    if not args.no_append:
        _common.append_results(f"The main job's memory against its buffer, {args.preset} preset "
                               "(benchmarks/training_memory.py)", _common.command_line(), table, notes=notes)


if __name__ == "__main__":
    main()
