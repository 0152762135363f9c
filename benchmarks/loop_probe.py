"""The main job with its training loop's host steps timed, chunk by chunk.

    python benchmarks/loop_probe.py --preset paper --run RUN      # any `python -m arbjax.train` flags

It runs `arbjax.train.main` with the flags given, with timers around the steps of the training
loop (`arbjax.run.training.train`): each call of the compiled training chunk ("dispatch"), the
metrics' copy to the host (`sharding.unshard`), `append_metrics`, the checkpoint offer and the
progress report. Its last line, `LOOP [...]`, lists them as [step, seconds since the first
chunk's call, seconds taken]. Where a chunk's call takes as long as the chunk runs, the program
is driven from the host (a GPU's loops read their trip test back every iteration), and the
steps after it run while the device waits.
"""

import functools
import json
import sys
import time

import arbjax.run.training as training
from arbjax import sharding, train
from arbjax.run import folder as runs

LOG = []


def timed(name, fn):
    """`fn`, each call logged in `LOG` as (name, start, seconds)."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        out = fn(*args, **kwargs)
        LOG.append((name, start, time.perf_counter() - start))
        return out
    return wrapper


def main(argv=None) -> int:
    runs.append_metrics = timed("append_metrics", runs.append_metrics)
    sharding.unshard = timed("unshard", sharding.unshard)
    training.Checkpoints.offer = timed("offer", training.Checkpoints.offer)
    compiled_program, progress_bar = training.compiled_program, training.progress_bar
    training.compiled_program = lambda program, label, *a, **k: timed(
        f"dispatch {label.split(' (')[0]}", compiled_program(program, label, *a, **k))

    def timed_bar(*args, **kwargs):
        update, close = progress_bar(*args, **kwargs)
        return timed("report", update), close

    training.progress_bar = timed_bar
    rc = train.main(sys.argv[1:] if argv is None else argv)
    starts = [t for name, t, _ in LOG if name == "dispatch training program"]
    if starts:
        print("LOOP", json.dumps([(name, round(t - starts[0], 4), round(s, 4)) for name, t, s in LOG
                                  if t >= starts[0] - 1]))
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
