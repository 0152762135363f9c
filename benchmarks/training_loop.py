"""The main job's training loop (`arbjax.run.training.train`), chunk by chunk: where its
`train_s` goes between the chunks' compute, the metrics written after each, and the checkpoints.

One process trains a preset once to compile (or read back) its programs, then `--rounds` times
with the programs in memory, alternating three ways:
- `after every chunk`: `--checkpoint-interval 0` (`Checkpoints`, a worker thread, passes over a
  state only while the last write goes on);
- `every 30 s (default)`: as `python -m arbjax.train` does (`training.CHECKPOINT_INTERVAL_S`);
- `none`: every `arbjax.run.folder.save_checkpoint` call skipped, so what is left is the
  compute and the metrics.
Each row: `train_s` (the run's timings.json), the first chunk's seconds, the median of the others
(the wall time between two chunks' reports), the wait after the last chunk for the last
checkpoint (`Checkpoints.close`), and the checkpoints written with their seconds.

    python benchmarks/training_loop.py [--preset cpu] [--rounds 2]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

try:
    from benchmarks import _common
except ImportError:  # run as a script from the benchmarks folder
    import _common

import arbjax
from arbjax.run import folder as runs
from arbjax.run import training


def one_run(config, run_dir: Path, write_checkpoints: bool, interval: float = 0.0) -> dict:
    """Trains `config` into `run_dir`; the chunks' report times and the checkpoint writes."""
    reports, writes, closing, dispatched = [], [], [], []
    save, checkpoints = runs.save_checkpoint, training.Checkpoints

    def timed_save(run_dir, state, done):
        start = time.perf_counter()
        out = save(run_dir, state, done) if write_checkpoints else None
        writes.append(time.perf_counter() - start)
        return out

    class TimedCheckpoints(checkpoints):
        def close(self):
            start = time.perf_counter()
            super().close()
            closing.append(time.perf_counter() - start)

    runs.save_checkpoint, training.Checkpoints = timed_save, TimedCheckpoints
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            training.train(config, run_dir, checkpoint_interval=interval,
                           meanwhile=lambda: dispatched.append(time.perf_counter()),
                           progress=lambda done, planned, summary: reports.append(time.perf_counter()))
    finally:
        runs.save_checkpoint, training.Checkpoints = save, checkpoints
    timings = json.loads((run_dir / "timings.json").read_text())
    shutil.rmtree(run_dir)
    chunks = [b - a for a, b in zip(dispatched + reports[:-1], reports)]
    return {"train_s": timings["train_s"], "first": chunks[0],
            "others": statistics.median(chunks[1:]) if len(chunks) > 1 else float("nan"),
            "after_last": closing[0], "writes": writes if write_checkpoints else []}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu", choices=sorted(arbjax.PRESETS))
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--no-append", action="store_true", help="print the table, record nothing")
    args = parser.parse_args(argv)
    config = arbjax.PRESETS[args.preset]
    root = Path(tempfile.mkdtemp(prefix="arbjax-training-loop-"))
    start = time.perf_counter()
    one_run(config, root / "first", False)
    print(f"first run (compiles or reads back the programs): {time.perf_counter() - start:.1f} s", flush=True)
    rows = []
    for _ in range(args.rounds):
        for name, write, interval in (("after every chunk", True, 0.0),
                                      (f"every {training.CHECKPOINT_INTERVAL_S:g} s (default)", True,
                                       training.CHECKPOINT_INTERVAL_S),
                                      ("none", False, 0.0)):
            r = one_run(config, root / f"run_{len(rows)}", write, interval)
            w = r["writes"]
            rows.append([name, f"{r['train_s']:.2f}", f"{r['first']:.3f}", f"{r['others']:.3f}",
                         f"{r['after_last']:.3f}",
                         f"{len(w)}: {sum(w):.2f} s, at most {max(w):.2f} s" if w else "-"])
            print(rows[-1], flush=True)
    shutil.rmtree(root)
    table = _common.markdown_table(
        ["checkpoints", "train_s", "first chunk (s)", "other chunks, median (s)", "after the last chunk (s)",
         "checkpoints written"], rows)
    print(table)
    if not args.no_append:
        _common.append_results(
            f"Training loop, {args.preset} preset (benchmarks/training_loop.py)", _common.command_line(), table,
            notes=f"{config.seeds * len(config.variants)} agents, {config.ddpg.num_episodes // config.chunk} chunks of "
                  f"{config.chunk} episodes; the programs in memory (a first run compiled them). A chunk's seconds: "
                  "from one chunk's report to the next (the first: from its dispatch). 'After the last chunk': "
                  "`Checkpoints.close`, the wait for the last checkpoint.")


if __name__ == "__main__":
    main()
