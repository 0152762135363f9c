"""The README's Python example (`arbjax.train`, then `arbjax.evaluate`) run again and again in one
process: the first run compiles (or reads back) its programs; a run with the same config after it
takes them from memory (`arbjax.run.exported`); `--forget` runs drop them first
(`exported.forget()`), so read them back from the caches on disk, as a new process would. One
line per run, in a folder of its own (runs/ under the current directory):

    ARBJAX_CACHE_DIR=$(mktemp -d) python benchmarks/repeat_run.py
"""

import contextlib
import io
import sys
import time

import arbjax
from arbjax.run import exported

cpu = arbjax.PRESETS["cpu"]
CONFIG = cpu.replace(seeds=1, chunk=2, pretrain_episodes=2, pretrain_steps=20,
                     ddpg=cpu.ddpg.replace(num_episodes=4, warmup_episodes=1, actor_delay_episodes=1,
                                           batch_size=16, buffer_size=500))


def once(name: str, forget: bool = False) -> None:
    if forget:
        exported.forget()
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        run = arbjax.train(CONFIG, f"runs/repeat_{name}", overwrite=True, progress=False)
        arbjax.evaluate(run, episodes=4, seed=777)
    print(f"{name}: train and evaluate {time.perf_counter() - start:.1f} s", file=sys.stdout, flush=True)


if __name__ == "__main__":
    once("first")
    for i in (1, 2):
        once(f"kept_{i}")
        once(f"forget_{i}", forget=True)
