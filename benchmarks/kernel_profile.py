"""Each Pallas kernel of the training step alone on a GPU: its time per call, from a profile.

    python benchmarks/kernel_profile.py [--seeds 12] [--calls 100] [--num-warps 4 8] [--rows-per-program 16 32]
                                        [--precision highest default]

Kernels: the fused update's two row-parallel kernels (`ddpg_critic_rows`, `ddpg_actor_rows`;
`arbjax.fused_update`) at each rows per program and warps, on random minibatches of 128 rows;
the forward kernel (`mlp_forward`, `arbjax.fused_forward`) of the sub-policy (4 rows a seed:
the goals and the user's query) and of acting's actor with the paper's head (1 row a seed) at
each warps and product precision. Each is a compiled `lax.scan` of `--calls` calls vmapped over
`--seeds` seeds, run once warm and once under the profiler (`benchmarks/_profile.py`); the
table gives each kernel's GPU time per call and the scan's wall time per call, beside the same
work in XLA's ops. Off a GPU the kernels run in Pallas' interpreter (a check that the script
runs; no profile, times meaningless).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import jax

sys.path.insert(1, str(Path(__file__).resolve().parents[1]))
sys.path.insert(1, str(Path(__file__).resolve().parent))

import _profile  # noqa: E402
import update_throughput  # noqa: E402
from _common import append_results, command_line, markdown_table  # noqa: E402

from arbjax import arbitration, sharding, subpolicy  # noqa: E402
from arbjax import env as env_lib  # noqa: E402
from arbjax import fused_forward as ff  # noqa: E402

HEAD = ("Dense_0", "Dense_1", "Dense_2", "Dense_3")


def _time(compiled, args, calls: int, gpu: bool, folder: str):
    """(wall us per call, {kernel name: GPU us per call}) of a compiled scan of `calls` calls."""
    jax.block_until_ready(compiled(*args))
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    wall = (time.perf_counter() - t0) / calls * 1e6
    kernels = {}
    if gpu:
        summary = _profile.profile_call(compiled, *args, steps=calls, folder=folder)
        kernels = {name: us for name, _, us in summary.get("top", [])}
    return wall, kernels


def _compile(fn, *args):
    return jax.jit(fn, compiler_options=dict(sharding.LOOP_COMPILER_OPTIONS)).lower(*args).compile()


def forward_cases(seeds: int, calls: int, interpret: bool):
    """(label, rows per seed, make(num_warps, precision) -> fn or None for XLA's, args)."""
    env_config = env_lib.EnvConfig()
    policy = subpolicy.load(None, env_config)
    depth = len(policy.config.hidden)
    sub_stage = ff.stage(policy.params, [f"Dense_{i}" for i in range(depth + 1)], ("gelu",) * depth + ("none",))
    x_sub = jax.random.normal(jax.random.key(0), (seeds, calls, 4, 13))

    def sub(warps, precision):
        if warps is None:  # XLA's reductions (the sub-policy's CUDA path without its kernel)
            return jax.vmap(lambda x: jax.lax.scan(
                lambda c, xt: (c, subpolicy.apply_mlp(policy.params, xt, depth)), 0.0, x)[1])
        return jax.vmap(lambda x: jax.lax.scan(
            lambda c, xt: (c, ff.forward([sub_stage], xt, 2, num_warps=warps, precision=precision,
                                         interpret=interpret)), 0.0, x)[1])

    config = arbitration.default_ddpg_config(80)
    networks = arbitration.make_networks(config, 17)
    params = jax.vmap(networks.actor.init)(jax.random.split(jax.random.key(1), seeds))
    x_act = jax.random.normal(jax.random.key(2), (seeds, calls, 17))

    def actor(warps, precision):
        if warps is None:
            return jax.vmap(lambda p, x: jax.lax.scan(lambda c, xt: (c, networks.actor.apply(p, xt)), 0.0, x)[1])

        def one(p, x):
            stages = [ff.head_stage({"params": p["params"]["head"]}, HEAD, 2),
                      ff.stage(p, HEAD, ("relu", "relu", "relu", "tanh"))]
            return jax.lax.scan(lambda c, xt: (c, ff.forward(stages, xt, 2, num_warps=warps, precision=precision,
                                                             interpret=interpret)), 0.0, x)[1]

        return jax.vmap(one)

    return [("sub-policy forward (4 rows a seed)", sub, (x_sub,)),
            ("acting actor forward with head (1 row a seed)", actor, (params, x_act))]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=12)
    parser.add_argument("--calls", type=int, default=100)
    parser.add_argument("--num-warps", type=int, nargs="+", default=[4, 8])
    parser.add_argument("--rows-per-program", type=int, nargs="*", default=[16, 32])
    parser.add_argument("--precision", nargs="+", default=["highest", "default"], choices=sorted(ff.PRECISIONS))
    parser.add_argument("--profile", default="/tmp/kernel_profile", help="folder for the profiler's traces")
    parser.add_argument("--no-append", action="store_true")
    args = parser.parse_args(argv)
    if min(args.seeds, args.calls) < 1:
        parser.error("--seeds and --calls must be >= 1")
    gpu = jax.default_backend() == "gpu"
    if not gpu:
        print("not a GPU: the kernels run in Pallas' interpreter, without a profile (times meaningless)")
    rows = []

    def record(what, variant, compiled_args, fn, names):
        try:
            t0 = time.perf_counter()
            compiled = _compile(fn, *compiled_args)
            compile_s = time.perf_counter() - t0
            tag = "".join(c if c.isalnum() else "_" for c in f"{what}_{variant}")
            wall, kernels = _time(compiled, compiled_args, args.calls, gpu, os.path.join(args.profile, tag))
        except Exception as err:  # noqa: BLE001 - a failing variant is reported, the others still run
            print(f"{what}, {variant}: FAILED: {type(err).__name__}: {str(err)[:1500]}", flush=True)
            rows.append([what, variant, "failed", "-", "-"])
            return
        mine = {k: v for k, v in kernels.items() if any(n in k for n in names)} if names else {}
        shown = ", ".join(f"{k} {v:.1f}" for k, v in sorted(mine.items())) or ("-" if not gpu or not names else "none")
        rows.append([what, variant, f"{wall:.1f}", shown, f"{compile_s:.1f}"])
        print(rows[-1], flush=True)

    # The fused update's two kernels (and XLA's update beside them).
    config, networks, state, data, reward, terminated = update_throughput.setup(args.seeds, args.calls, 128)
    update_args = (state, data, reward, terminated)
    record("DDPG update", "XLA ops", update_args, jax.vmap(update_throughput.xla_run(config, networks)), None)
    if gpu:
        for r in args.rows_per_program:
            for w in args.num_warps:
                record("DDPG update", f"row-parallel kernels, {r} rows per program, {w} warps", update_args,
                       jax.vmap(update_throughput.fused_run(config, networks, w, 0, r)), ("ddpg_",))
    # The forward kernels.
    for what, make, fargs in forward_cases(args.seeds, args.calls, interpret=not gpu):
        record(what, "XLA ops", fargs, make(None, None), None)
        for w in args.num_warps:
            for p in args.precision:
                record(what, f"kernel, {w} warps, precision {p}", fargs, make(w, p), ("mlp_forward",))
    table = markdown_table(["work", "variant", f"wall us per call ({args.seeds} seeds)",
                            "its kernels' GPU us per call (profile)", "compile (s)"], rows)
    print(table)
    if not args.no_append:
        append_results("Pallas kernels alone (benchmarks/kernel_profile.py)", command_line(), table, notes=(
            f"A compiled scan of {args.calls} calls vmapped over {args.seeds} seeds, timed once warm; the kernels' "
            "GPU time from one more call under the profiler. Update: batch 128, the paper's networks with cached "
            "head features, random minibatches. Precision: the forward kernel's products (highest: float32; "
            "default: TF32)."))


if __name__ == "__main__":
    main()
