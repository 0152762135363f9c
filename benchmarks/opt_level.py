"""The main job's programs at XLA's backend optimisation levels and other XLA options: compile
seconds against run seconds, and whether the results keep their bits.

For the `cpu` preset's three programs (`train.lower_main_job`: set-up, training chunk,
evaluation), each lowered once and then compiled at each level of `--levels` (XLA's
`xla_backend_optimization_level`, LLVM's -O; "default" is XLA's own, 2) and with each option of
`--options` (an XLA compile option, NAME=VALUE, alone over XLA's defaults), without a persistent
cache, and the set-up and the training chunk each run on the same inputs. Whether a setting is
worth it is compile seconds saved against run seconds lost, over a job's chunks (the `cpu`
preset runs its training chunk 10 times, its set-up once), and only where the set-up's and the
chunk's outputs are bitwise XLA's default's (else the published runs no longer reproduce).

    python benchmarks/opt_level.py                       # default, 1 and 0
    python benchmarks/opt_level.py --levels default --options xla_llvm_disable_expensive_passes=true

It prints the table and records it (`benchmarks/results/`, `benchmarks/README.md`).
"""

from __future__ import annotations

import argparse
import hashlib
import pathlib
import sys
import time

import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _common  # noqa: E402

from arbjax import train  # noqa: E402
from arbjax.run.program import PRESETS, Program  # noqa: E402


def _seconds(fn, *args):
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - start


def _option(text: str) -> tuple[str, dict]:
    name, sep, value = text.partition("=")
    if not sep or not name.startswith("xla_"):
        raise SystemExit(f"--options {text!r}: expected an XLA option as NAME=VALUE (e.g. xla_cpu_use_xnnpack=false)")
    parsed = {"true": True, "false": False}.get(value.lower(), value)
    if isinstance(parsed, str):
        try:
            parsed = int(value)
        except ValueError:
            pass
    return text, {name: parsed}


def _digest(*trees) -> str:
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(trees):
        h.update(np.asarray(leaf).tobytes())
    return h.hexdigest()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levels", nargs="*", default=["default", "1", "0"])
    parser.add_argument("--options", nargs="*", default=[], help="XLA compile options, NAME=VALUE, one row each")
    parser.add_argument("--no-append", action="store_true")
    args = parser.parse_args(argv)
    settings = [(level, {} if level == "default" else {"xla_backend_optimization_level": int(level)})
                for level in args.levels] + [_option(o) for o in args.options]
    jax.config.update("jax_enable_compilation_cache", False)
    program = Program(PRESETS["cpu"])
    lowered = train.lower_main_job(program)
    keys, ids = program.keys(), program.variant_ids
    # An untimed compile first: the process's first compile also starts XLA's compiler (a few
    # seconds), which would otherwise count against the first row alone. With an option of its
    # own, so that no row's compile is this one's, kept in memory.
    lowered["evaluation"].compile(compiler_options={"xla_cpu_enable_fast_min_max": False})
    rows, reference = [], None
    for label, options in settings:
        compiled, compile_s = {}, {}
        for name in ("set-up", "training chunk", "evaluation"):
            start = time.perf_counter()
            compiled[name] = lowered[name].compile(compiler_options=options)
            compile_s[name] = time.perf_counter() - start
        _, placed = program.init.placed((keys, ids))
        state, setup_run = _seconds(compiled["set-up"], *placed)
        _, placed = program.run_chunk.placed((state, ids))
        (first, _), _first = _seconds(compiled["training chunk"], *placed)
        out, chunk_run = _seconds(compiled["training chunk"], first, placed[1])
        digest = _digest(state, out)
        if not options:
            reference = digest
        same = "-" if reference is None else ("yes" if digest == reference else "no")
        rows.append([label] + [f"{compile_s[n]:.1f}" for n in compile_s]
                    + [f"{setup_run:.2f}", f"{chunk_run:.2f}", same])
        print(rows[-1], flush=True)
    table = _common.markdown_table(
        ["XLA setting (backend optimisation level, or option)", "compile: set-up (s)", "compile: training chunk (s)",
         "compile: evaluation (s)", "run: set-up (s)", "run: one training chunk (s)",
         "results bitwise XLA's default's"], rows)
    print(table)
    if not args.no_append:
        _common.append_results(
            "XLA backend optimisation level (benchmarks/opt_level.py)", _common.command_line(), table,
            notes="The `cpu` preset's programs, each compiled without a persistent cache with each setting, one "
                  "after the other, after an untimed compile of the evaluation; a chunk is its second call (10 episodes "
                  "of 4 agents). The preset's job compiles "
                  "each program once and runs the set-up once and the chunk 10 times. Bits: a digest of the set-up's "
                  "state and the second chunk's outputs against the default row's (`-` without one).")


if __name__ == "__main__":
    main()
