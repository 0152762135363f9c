"""Each Pallas kernel of the training step alone on a GPU: its time per call, from a profile.

    python benchmarks/kernel_profile.py [--seeds 12] [--calls 100] [--num-warps 4 8] [--rows-per-program 16 32]
                                        [--forward-warps 1 2 4] [--precision highest default]
                                        [--reload on off] [--cuts 0 1 2 3] [--update-precision default highest]

Kernels: the fused update's two row-parallel kernels (`ddpg_critic_rows`, `ddpg_actor_rows`;
`arbjax.fused_update`) at each rows per program and warps, on random minibatches of 128 rows;
the forward kernel (`mlp_forward`, `arbjax.fused_forward`) of the sub-policy (4 rows a seed:
the goals and the user's query) and of acting's actor with the paper's head (1 row a seed) at
each warps and product precision; each with its weights read where they are used or all at the
start (`--reload`); and the actor's update kernel cut short after each of its parts (`--cuts`),
to find the part that makes it slow. Each is a compiled `lax.scan` of `--calls` calls vmapped over
`--seeds` seeds, run once warm and once under the profiler (`benchmarks/_profile.py`); the
table gives each kernel's GPU time per call and the scan's wall time per call, beside the same
work in XLA's ops. Off a GPU the kernels run in Pallas' interpreter (a check that the script
runs; no profile, times meaningless).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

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

    def sub(warps, precision, reload):
        if warps is None:  # XLA's reductions (the sub-policy's CUDA path without its kernel)
            return jax.vmap(lambda x: jax.lax.scan(
                lambda c, xt: (c, subpolicy.apply_mlp(policy.params, xt, depth)), 0.0, x)[1])
        return jax.vmap(lambda x: jax.lax.scan(
            lambda c, xt: (c, ff.forward([sub_stage], xt, 2, num_warps=warps, precision=precision,
                                         reload_weights=reload, interpret=interpret)), 0.0, x)[1])

    config = arbitration.default_ddpg_config(80)
    networks = arbitration.make_networks(config, 17)
    params = jax.vmap(networks.actor.init)(jax.random.split(jax.random.key(1), seeds))
    x_act = jax.random.normal(jax.random.key(2), (seeds, calls, 17))

    def actor(warps, precision, reload):
        if warps is None:
            return jax.vmap(lambda p, x: jax.lax.scan(lambda c, xt: (c, networks.actor.apply(p, xt)), 0.0, x)[1])

        def one(p, x):
            stages = [ff.head_stage({"params": p["params"]["head"]}, HEAD, 2),
                      ff.stage(p, HEAD, ("relu", "relu", "relu", "tanh"))]
            return jax.lax.scan(lambda c, xt: (c, ff.forward(stages, xt, 2, num_warps=warps, precision=precision,
                                                             reload_weights=reload, interpret=interpret)), 0.0, x)[1]

        return jax.vmap(one)

    return [("sub-policy forward (4 rows a seed)", sub, (x_sub,)),
            ("acting actor forward with head (1 row a seed)", actor, (params, x_act))]


ACTOR_CUTS = ("actor forward", "+ critic forward", "+ critic backward to the action", "+ actor backward (all)")


def _oriented(matrix, layout, transposed: bool):
    """A net's flat matrix laid out again with every kernel (in, out) (`transposed` False) or
    (out, in): (matrix, layout). A product with it then needs no transpose in the kernel."""
    from arbjax import fused_update as fu

    blocks, entries, row = [], [], 0
    for e, a in zip(layout.entries, fu._slots(matrix, layout), strict=True):
        if e.rows > 1:  # a kernel (a bias is one row)
            a = a.T if e.transposed != transposed else a
        entries.append(fu._Slot(row, a.shape[0], a.shape[1], transposed and e.rows > 1))
        blocks.append(a)
        row += a.shape[0]
    width = max(e.cols for e in entries)
    out = fu._NetLayout(height=row, width=width, entries=tuple(entries))
    return fu._flat(out, blocks), out


def actor_cut_run(networks, rows: int, reload: bool, cut: int, interpret: bool, loaded_action: bool = False,
                  through_memory: bool = False, no_transposes: bool = False):
    """The row-parallel actor kernel (`fused_update._actor_rows_kernel`) stopped after its
    `cut`-th part (`ACTOR_CUTS`), writing a sum of what it computed so nothing is dead: which
    part makes the kernel slow. `loaded_action`: the critic reads an action loaded from memory
    (the actor input's block) instead of the actor's output, and the actor forward is skipped
    (with `cut` 1 or 2). `through_memory`: the actor's output stored to an output block and
    read back (after a barrier) before the critic reads it. `no_transposes`: the critic read
    from two more matrices (`_oriented`), its kernels (in, out) for the forward pass and (out,
    in) for the backward one, so no product transposes an operand. A scan over the calls, to
    vmap over seeds."""
    from jax.experimental import pallas as pl

    from arbjax import fused_update as fu

    spec = dataclasses.replace(networks.fused, rows_per_program=rows, reload_weights=reload)

    def kernel(la, lc, batch_size, xa, xc, actor, critic, *refs):
        if no_transposes:
            (c_fwd, lf), (c_bwd, lb) = refs[0:2], refs[2:4]
            o_sums, o_mu = refs[4:]
            fwd, f_trans = fu._load_flat(c_fwd, lf, reload), lf.trans
            bwd, b_trans = fu._load_flat(c_bwd, lb, reload), lb.trans
        else:
            o_sums, o_mu = refs
            fwd = bwd = fu._load_flat(critic, lc, reload)
            f_trans = b_trans = lc.trans
        act, x = fu._load_flat(actor, la, reload), xc[...]
        if loaded_action:
            mu = xa[...]
            total = jnp.float32(0.0)
        else:
            mu, a_inputs, a_pre = fu._actor_forward(act, xa[...], la.trans)
            total = jnp.sum(mu)
        o_mu[...] = mu
        if through_memory:
            if not interpret:
                from jax.experimental.pallas import triton as pl_triton

                pl_triton.debug_barrier()
            mu = o_mu[...]
        if cut >= 1:
            q_pi, inputs, pre = fu._critic_forward(fwd, x, mu, f_trans)
            total += jnp.sum(q_pi)
            if cut >= 2:
                dq = jnp.full_like(q_pi, -1.0 / batch_size)
                _, d_mu = fu._critic_backward(bwd, x, mu, inputs, pre, dq, False, b_trans)
                total += jnp.sum(d_mu)
                if cut >= 3:
                    total += sum(jnp.sum(g) for g in fu._actor_backward(act, a_inputs, a_pre, mu, d_mu, la.trans))
        o_sums[0] = total

    def run(state, data):
        packed = fu.pack(spec, state, 2)
        la, lc = packed.layout
        extra, layouts = (), ()
        if no_transposes:
            (m_f, l_f), (m_b, l_b) = _oriented(packed.critic[0], lc, False), _oriented(packed.critic[0], lc, True)
            extra, layouts = (m_f, m_b), (l_f, l_b)

        def body(c, x):
            xa, _, xc, _, _ = (fu.pad_inputs(v) for v in x)
            batch_size = xa.shape[0]
            programs = batch_size // rows
            rows_of = lambda v: pl.BlockSpec((rows, v.shape[1]), lambda i: (i, 0))  # noqa: E731
            whole = lambda v: pl.BlockSpec(v.shape, lambda i: (0, 0))  # noqa: E731
            def body_kernel(*r):
                if not no_transposes:
                    return kernel(la, lc, batch_size, *r)
                xa_r, xc_r, a_r, c_r, f_r, b_r, *outs = r
                return kernel(la, lc, batch_size, xa_r, xc_r, a_r, c_r, f_r, layouts[0], b_r, layouts[1], *outs)

            out, mu = pl.pallas_call(
                body_kernel, grid=(programs,), name="ddpg_actor_cut",
                in_specs=[rows_of(xa), rows_of(xc), whole(packed.actor[0]), whole(packed.critic[0])]
                + [whole(m) for m in extra],
                out_specs=[pl.BlockSpec((None, fu._SCALARS), lambda i: (i, 0)),
                           pl.BlockSpec((rows, xa.shape[1]), lambda i: (i, 0))],
                out_shape=[jax.ShapeDtypeStruct((programs, fu._SCALARS), jnp.float32),
                           jax.ShapeDtypeStruct(xa.shape, jnp.float32)], interpret=interpret,
                **fu.compiler_params(spec.num_warps, interpret))(xa, xc, packed.actor[0], packed.critic[0], *extra)
            return c + jnp.sum(out[:, 0]) + mu[0, 0], None

        return jax.lax.scan(body, jnp.float32(0.0), data)[0]

    return run


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=12)
    parser.add_argument("--calls", type=int, default=100)
    parser.add_argument("--num-warps", type=int, nargs="+", default=[4, 8], help="the update kernels' warps")
    parser.add_argument("--forward-warps", type=int, nargs="+", default=[1, 2, 4], help="the forward kernels' warps")
    parser.add_argument("--rows-per-program", type=int, nargs="*", default=[16, 32])
    parser.add_argument("--precision", nargs="+", default=["highest", "default"], choices=sorted(ff.PRECISIONS))
    parser.add_argument("--reload", nargs="+", default=["on", "off"], choices=["on", "off"],
                        help="weights read at each use (FusedMLP.reload_weights) or all at a kernel's start")
    parser.add_argument("--cuts", type=int, nargs="*", default=list(range(len(ACTOR_CUTS))),
                        help=f"the actor kernel stopped after these parts (0-{len(ACTOR_CUTS) - 1}: "
                             f"{'; '.join(ACTOR_CUTS)}), at the first rows per program and warps")
    parser.add_argument("--update-precision", nargs="+", default=["default"], choices=["default", "highest"],
                        help="the update kernels' and the cut kernels' products: TF32 (default) or float32")
    parser.add_argument("--cut-warps", type=int, nargs="*", default=[],
                        help="more warps for the actor kernel cut after the critic forward")
    parser.add_argument("--update", choices=["on", "off"], default="on", help="the whole update's kernels")
    parser.add_argument("--forward", choices=["on", "off"], default="on", help="the forward kernels")
    parser.add_argument("--profile", default="/tmp/kernel_profile", help="folder for the profiler's traces")
    parser.add_argument("--no-append", action="store_true")
    args = parser.parse_args(argv)
    if min(args.seeds, args.calls) < 1:
        parser.error("--seeds and --calls must be >= 1")
    gpu = jax.default_backend() == "gpu"
    if not gpu:
        print("not a GPU: the kernels run in Pallas' interpreter, without a profile (times meaningless)")
    rows = []

    def record(what, variant, compiled_args, fn, names, products="default"):
        # products: the update kernels' products as traced (their `jnp.dot`s take JAX's default
        # matmul precision: "default" lowers to TF32 in Triton, "highest" to float32).
        if products != "default":
            variant += f", {products} precision products"
        try:
            t0 = time.perf_counter()
            with jax.default_matmul_precision(products) if products != "default" else contextlib.nullcontext():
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
    if gpu and args.update == "on":
        for r in args.rows_per_program:
            for w in args.num_warps:
                for reload in args.reload:
                    for p in args.update_precision:
                        fn = update_throughput.fused_run(config, networks, w, 0, r, reload_weights=reload == "on")
                        record("DDPG update", f"row-parallel kernels, {r} rows per program, {w} warps, "
                               f"reload {reload}", update_args, jax.vmap(fn), ("ddpg_",), p)
    if args.cuts and args.rows_per_program:
        r, w = args.rows_per_program[0], args.num_warps[0]
        cut_networks = dataclasses.replace(networks, fused=dataclasses.replace(networks.fused, num_warps=w))
        for cut in args.cuts:
            for reload in args.reload:
                for p in args.update_precision:
                    fn = actor_cut_run(cut_networks, r, reload == "on", cut, interpret=not gpu)
                    record("actor kernel, cut", f"{ACTOR_CUTS[cut]}; {r} rows, {w} warps, reload {reload}",
                           (state, data), jax.vmap(fn), ("ddpg_",), p)
            if cut in (1, 2):  # the critic on an action read from memory, not the actor's output
                fn = actor_cut_run(cut_networks, r, True, cut, interpret=not gpu, loaded_action=True)
                record("actor kernel, cut", f"{ACTOR_CUTS[cut]}, the critic on a loaded action (no actor); "
                       f"{r} rows, {w} warps, reload on", (state, data), jax.vmap(fn), ("ddpg_",))
                fn = actor_cut_run(cut_networks, r, True, cut, interpret=not gpu, through_memory=True)
                record("actor kernel, cut", f"{ACTOR_CUTS[cut]}, the actor's output through memory; "
                       f"{r} rows, {w} warps, reload on", (state, data), jax.vmap(fn), ("ddpg_",))
                fn = actor_cut_run(cut_networks, r, True, cut, interpret=not gpu, no_transposes=True)
                record("actor kernel, cut", f"{ACTOR_CUTS[cut]}, no transposed operands; "
                       f"{r} rows, {w} warps, reload on", (state, data), jax.vmap(fn), ("ddpg_",))
    for w in args.cut_warps:
        cut_networks = dataclasses.replace(networks, fused=dataclasses.replace(networks.fused, num_warps=w))
        fn = actor_cut_run(cut_networks, args.rows_per_program[0], True, 1, interpret=not gpu)
        record("actor kernel, cut", f"{ACTOR_CUTS[1]}; {args.rows_per_program[0]} rows, {w} warps, reload on",
               (state, data), jax.vmap(fn), ("ddpg_",))
    # The forward kernels.
    for what, make, fargs in forward_cases(args.seeds, args.calls, interpret=not gpu) if args.forward == "on" else []:
        record(what, "XLA ops", fargs, make(None, None, None), None)
        for w in args.forward_warps:
            for p in args.precision:
                for reload in args.reload:
                    record(what, f"kernel, {w} warps, precision {p}, reload {reload}", fargs,
                           make(w, p, reload == "on"), ("mlp_forward",))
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
