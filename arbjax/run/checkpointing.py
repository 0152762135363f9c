"""`Checkpoints`: the training's checkpoints, written in a worker thread while it trains.

A checkpoint (`arbjax.run.folder.save_checkpoint`) holds the whole training state, replay
buffers included; `--checkpoint-interval` sets how often one is written.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import pathlib
import time
from collections.abc import Callable

import jax

from arbjax.run import folder as runs

# Seconds of training between two checkpoints (`--checkpoint-interval`), on one process: a kill
# loses about this much of the training, plus a chunk and a write, and a run keeps a checkpoint
# per interval (each holds the replay buffers). benchmarks/training_loop.py times the training
# with each policy.
CHECKPOINT_INTERVAL_S = 30.0


class Checkpoints:
    """The training's checkpoints, written in a worker thread while the training goes on.

    Each chunk's state is offered (`offer`). It is written once `interval` seconds have passed
    since the last write began (the training's start counts as one), unless that write is still
    going; otherwise it is passed over for a later one. The run's last state is always written,
    once the write before it is done. So a host that writes slower than the devices train
    checkpoints less often instead of holding the training back; with `interval=0` it writes
    every chunk's state that it can. Over several processes every chunk's state is written, in
    the calling thread (their saves meet at barriers, so they must make the same choices, which
    a clock of each process's own cannot promise). `written`: the episode counts of the finished
    writes, in order.
    """

    def __init__(self, run_dir: pathlib.Path, every_chunk: bool | None = None,
                 interval: float = CHECKPOINT_INTERVAL_S, clock: Callable[[], float] = time.monotonic):
        self.run_dir = run_dir
        self.every_chunk = jax.process_count() > 1 if every_chunk is None else every_chunk
        self.interval, self._clock = interval, clock
        self._began = clock()
        self.written: list[int] = []
        self._pool = None if self.every_chunk else concurrent.futures.ThreadPoolExecutor(
            1, thread_name_prefix="arbjax-checkpoint")
        self._writing: concurrent.futures.Future | None = None

    def _write(self, state, done: int) -> None:
        runs.save_checkpoint(self.run_dir, state, done)
        self.written.append(done)

    def offer(self, state, done: int, last: bool = False) -> bool:
        """Writes `state` as the checkpoint after `done` episodes, or passes it over (returns
        False) while the interval since the last write has not passed or that write is still
        going, unless `last`. Raises what an earlier write raised."""
        if self._pool is None:
            self._write(state, done)
            return True
        if self._writing is not None and self._writing.done():
            self.wait()  # a failed write is raised at the next chunk, not at the next one due
        if not last and (self._clock() - self._began < self.interval
                         or (self._writing is not None and not self._writing.done())):
            return False
        self.wait()
        self._began = self._clock()
        self._writing = self._pool.submit(self._write, state, done)
        return True

    def wait(self) -> None:
        """Waits for the write in progress, if any; raises what it raised."""
        writing, self._writing = self._writing, None
        if writing is not None:
            writing.result()

    def end(self) -> None:
        """`close` on the way out of a failed training: the write in flight ends first, its
        checkpoint kept (a process that exits mid-write cuts it off and leaves it half-written),
        and what the write raised is dropped, the training's own error being the one raised."""
        with contextlib.suppress(Exception):  # the error that stopped the training is raised instead
            self.close()

    def close(self) -> None:
        """`wait`, then ends the worker thread."""
        try:
            self.wait()
        finally:
            if self._pool is not None:
                self._pool.shutdown()
