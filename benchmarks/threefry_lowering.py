"""The CPU's lowering of JAX's threefry PRNG: rolled (JAX's choice for the CPU, a 5-iteration
loop per draw) against unrolled (its choice elsewhere, 20 rounds inline), for the cpu preset's
programs: compile seconds, and whether each program's outputs are the same bits.

Each lowering runs in a process of its own (the lowering is registered process-wide), with no
persistent cache; the processes alternate, `--rounds` times each.

    python benchmarks/threefry_lowering.py [--rounds 2] [--no-append]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

try:
    from benchmarks import _common
except ImportError:  # run as a script from the benchmarks folder
    import _common

PROGRAMS = ("actor init", "scene reset", "set-up", "training chunk")


def child(lowering: str, state_file: str) -> None:
    """Compiles and runs each program with `lowering`; prints {program: [seconds, digest]}. The
    rolled run saves its set-up's output to `state_file`, and the unrolled run gives that to its
    training chunk, so that the two chunks start from the same bits."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    if lowering == "unrolled":
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32

        mlir.register_lowering(threefry2x32.threefry2x32_p, threefry2x32._threefry2x32_lowering_rule, platform="cpu")
    import arbjax
    from arbjax import compilation
    from arbjax.run.program import Program

    program = Program(arbjax.PRESETS["cpu"])
    arb = program.arb_env
    actor, obs = arb.actor(), jnp.zeros((arb.observation_size,))
    keys, variants = program.keys(), program.variant_ids
    out = {}

    def timed(name, fn, *args):
        lowered = jax.jit(fn).lower(*args)
        start = time.perf_counter()
        compiled = compilation.compile_lowered(lowered)
        seconds = time.perf_counter() - start
        result = compiled(*args)
        leaves = jax.tree_util.tree_leaves(result)
        digest = hashlib.sha256(b"".join(np.asarray(x).tobytes() for x in leaves)).hexdigest()[:16]
        out[name] = [seconds, digest, 0.0]
        return result

    timed("actor init", jax.vmap(lambda k: actor.init(k, obs)), keys)
    timed("scene reset", jax.vmap(arb.reset), keys)
    state = timed("set-up", program.init, keys, variants)
    leaves, tree = jax.tree_util.tree_flatten(state)
    if lowering == "rolled":
        np.savez(state_file, *[np.asarray(x) for x in leaves])
    else:
        with np.load(state_file) as saved:
            rolled = [saved[f"arr_{i}"] for i in range(len(leaves))]
        out["set-up"][2] = max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)), initial=0.0))
                               for x, y in zip(leaves, rolled))
        state = jax.tree_util.tree_unflatten(tree, rolled)
    timed("training chunk", program.run_chunk, state, variants)
    print(json.dumps(out))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-append", action="store_true", help="print the table, record nothing")
    parser.add_argument("--child", choices=("rolled", "unrolled"), help=argparse.SUPPRESS)
    parser.add_argument("--state-file", help=argparse.SUPPRESS)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args(argv)
    if args.child:
        return child(args.child, args.state_file)
    env = {**os.environ, "JAX_ENABLE_COMPILATION_CACHE": "false", "JAX_PLATFORMS": "cpu"}
    runs = {"rolled": [], "unrolled": []}
    state_file = os.path.join(tempfile.mkdtemp(prefix="arbjax-threefry-"), "setup.npz")
    for _ in range(args.rounds):
        for lowering in ("rolled", "unrolled"):
            done = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", lowering,
                                   "--state-file", state_file], env=env, capture_output=True, text=True, check=True)
            runs[lowering].append(json.loads(done.stdout.strip().splitlines()[-1]))
            print(lowering, runs[lowering][-1], flush=True)
    shutil.rmtree(os.path.dirname(state_file))

    def seconds(lowering, name):
        return " / ".join(f"{r[name][0]:.2f}" for r in runs[lowering])

    def same(name):
        digests = {r[name][1] for lowering in runs for r in runs[lowering]}
        return "yes" if len(digests) == 1 else "no"

    def largest(name):
        return f"{max(r[name][2] for r in runs['unrolled']):.3g}"

    rows = [[name, seconds("rolled", name), seconds("unrolled", name), same(name), largest(name)] for name in PROGRAMS]
    table = _common.markdown_table(
        ["cpu preset's program", "compile, rolled (JAX's CPU default) (s)", "compile, unrolled (s)",
         "outputs the same bits", "largest difference of an output"], rows)
    print(table)
    if not args.no_append:
        _common.append_results(
            "Threefry lowering on the CPU (benchmarks/threefry_lowering.py)", _common.command_line(), table,
            notes="Each lowering in a fresh process without a persistent cache, the two alternating (`--rounds` "
                  "times each). A program's outputs are compared by a digest of their bytes; the set-up's also "
                  "element by element with the rolled run's (its largest difference; the other programs' is 0 where "
                  "their digests agree). Both training chunks start from the rolled set-up's output.")


if __name__ == "__main__":
    main()
