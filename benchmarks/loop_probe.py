"""The main job with its training loop's host steps timed, chunk by chunk.

    python benchmarks/loop_probe.py --preset paper --run RUN      # any `python -m arbjax.train` flags

It runs `arbjax.train.main` with the flags given, with timers around the steps of the training
loop (`arbjax.run.training.train`): each call of the compiled training chunk ("dispatch"), the
metrics' copy to the host (`sharding.unshard`), `append_metrics`, the checkpoint offer and the
progress report. Its last line, `LOOP [...]`, lists them as [step, seconds since the first
chunk's call, seconds taken]. Where a chunk's call takes as long as the chunk runs, the program
is driven from the host (a GPU's loops read their trip test back every iteration), and the
steps after it run while the device waits.

    ARBJAX_PROBE_AGAIN=N python benchmarks/loop_probe.py --preset paper --run RUN

also calls the compiled training chunk N more times once the main job is done, in the same
process, from the state the last chunk returned, each call blocked on: its line `AGAIN [...]`
lists the seconds of each. Against the loop's own calls, it tells whether a chunk runs slower
during the training loop than after it (work beside the loop) or in this process at all (the
process's state). The line `THREADS [...]` lists the CPU seconds each of the process's threads
used from the first chunk's call to the last chunk's end (its metrics read), busiest first, with
its name.
"""

import functools
import json
import os
import pathlib
import sys
import threading
import time

import arbjax.run.training as training
from arbjax import sharding, train
from arbjax.run import folder as runs

LOG = []
LAST = {}  # the last call of the training chunk: its function, arguments and outputs
THREADS = {}  # thread id -> (name, CPU seconds) at the first chunk's call


def thread_cpu() -> dict[int, tuple[str, float]]:
    """{thread id: (name, user + system CPU seconds)} of this process's threads (Linux /proc)."""
    out, tick = {}, os.sysconf("SC_CLK_TCK")
    python = {t.native_id: t.name for t in threading.enumerate()}  # Python's own names for its threads
    for task in pathlib.Path("/proc/self/task").iterdir():
        try:
            name = python.get(int(task.name)) or (task / "comm").read_text().strip()
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            out[int(task.name)] = (name, (int(fields[11]) + int(fields[12])) / tick)
        except (OSError, IndexError, ValueError):  # a thread that ended meanwhile
            continue
    return out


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
    offer = timed("offer", training.Checkpoints.offer)

    def offer_and_count(self, state, done, last=False):  # a chunk's metrics are on the host: it ended
        LAST["threads"] = thread_cpu()
        return offer(self, state, done, last)

    training.Checkpoints.offer = offer_and_count
    compiled_program, progress_bar = training.compiled_program, training.progress_bar

    def compiled_and_kept(program, label, *a, **k):
        fn = compiled_program(program, label, *a, **k)
        if not label.startswith("training program"):
            return timed(f"dispatch {label.split(' (')[0]}", fn)

        def chunk(*args):
            if not THREADS:
                THREADS.update(thread_cpu())
            out = fn(*args)
            LAST.update(fn=fn, args=args, out=out)
            return out
        return timed("dispatch training program", chunk)

    training.compiled_program = compiled_and_kept

    def timed_bar(*args, **kwargs):
        update, close = progress_bar(*args, **kwargs)
        return timed("report", update), close

    training.progress_bar = timed_bar
    rc = train.main(sys.argv[1:] if argv is None else argv)
    starts = [t for name, t, _ in LOG if name == "dispatch training program"]
    if starts:
        print("LOOP", json.dumps([(name, round(t - starts[0], 4), round(s, 4)) for name, t, s in LOG
                                  if t >= starts[0] - 1]))
    if THREADS and "threads" in LAST:
        used = [(name, round(cpu - THREADS.get(tid, (name, 0.0))[1], 3)) for tid, (name, cpu) in LAST["threads"].items()]
        print("THREADS", json.dumps(sorted(used, key=lambda row: -row[1])[:12]))
    again = int(os.environ.get("ARBJAX_PROBE_AGAIN", "0"))
    if again and "fn" in LAST:
        import jax

        state, seconds = LAST["out"][0], []
        for _ in range(again):
            start = time.perf_counter()
            out = jax.block_until_ready(LAST["fn"](state, *LAST["args"][1:]))
            seconds.append(round(time.perf_counter() - start, 4))
            state = out[0]
        print("AGAIN", json.dumps(seconds))
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
