"""The main job's programs at XLA's backend optimisation levels: compile seconds against run seconds.

For the `cpu` preset's three programs (`train.lower_main_job`: set-up, training chunk,
evaluation), each lowered once and then compiled at each level of `--levels` (XLA's
`xla_backend_optimization_level`, LLVM's -O; "default" is XLA's own, 2), without a persistent
cache, and the set-up and the training chunk each run on the same inputs. Whether a lower level
is worth it is compile seconds saved against run seconds lost, over a job's chunks (the `cpu`
preset runs its training chunk 10 times, its set-up once); the levels' results differ in the last
bits.

    python benchmarks/opt_level.py                       # default, 1 and 0
    python benchmarks/opt_level.py --levels default 0

It prints the table and records it (`benchmarks/results/`, `benchmarks/README.md`).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _common  # noqa: E402

from arbjax import train  # noqa: E402
from arbjax.run.program import PRESETS, Program  # noqa: E402


def _seconds(fn, *args):
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - start


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levels", nargs="+", default=["default", "1", "0"])
    parser.add_argument("--no-append", action="store_true")
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_compilation_cache", False)
    program = Program(PRESETS["cpu"])
    lowered = train.lower_main_job(program)
    keys, ids = program.keys(), program.variant_ids
    rows = []
    for level in args.levels:
        options = {} if level == "default" else {"xla_backend_optimization_level": int(level)}
        compiled, compile_s = {}, {}
        for name in ("set-up", "training chunk", "evaluation"):
            start = time.perf_counter()
            compiled[name] = lowered[name].compile(compiler_options=options)
            compile_s[name] = time.perf_counter() - start
        _, placed = program.init.placed((keys, ids))
        state, setup_run = _seconds(compiled["set-up"], *placed)
        _, placed = program.run_chunk.placed((state, ids))
        (state, _), _first = _seconds(compiled["training chunk"], *placed)
        _, chunk_run = _seconds(compiled["training chunk"], state, placed[1])
        rows.append([level] + [f"{compile_s[n]:.1f}" for n in compile_s] + [f"{setup_run:.2f}", f"{chunk_run:.2f}"])
        print(rows[-1], flush=True)
    table = _common.markdown_table(
        ["backend optimisation level", "compile: set-up (s)", "compile: training chunk (s)", "compile: evaluation (s)",
         "run: set-up (s)", "run: one training chunk (s)"], rows)
    print(table)
    if not args.no_append:
        _common.append_results(
            "XLA backend optimisation level (benchmarks/opt_level.py)", _common.command_line(), table,
            notes="The `cpu` preset's programs, each compiled without a persistent cache at each level, one after "
                  "the other; a chunk is its second call (10 episodes of 4 agents). The preset's job compiles each "
                  "program once and runs the set-up once and the chunk 10 times.")


if __name__ == "__main__":
    main()
