"""Trajectories per second of the RRT -> Gauss-Newton -> replay dataset pipeline.

Rows:
- `batched JAX, B=...`: `make_generate_batch`, every stage vmapped over B problems in one
  compiled call (what `python -m arbjax.rrt_dataset` runs per batch).
- `sequential baseline`: what a user would otherwise write, one problem at a time: the same
  RRT jitted for a single problem, then `scipy.optimize.least_squares` (trust-region
  reflective, joint-limit bounds) on the same residual vector with jitted JAX residuals and a
  jitted dense `jax.jacfwd` Jacobian called per problem, then the same jitted env replay.
- `full generate(N)` (with `--full N`): the whole impure shell, batches plus host-side
  filtering, after a warm-up call has compiled the batch.

Extrapolated seconds for 24K kept trajectories are 24000 / (kept trajectories per second).
Usage:

    python benchmarks/rrt_dataset_throughput.py [--batch-sizes 64,256] [--baseline 8]
        [--full 0] [--stages] [--results PATH] [--no-append]
"""

from __future__ import annotations

import os

# One BLAS thread for the baseline's LAPACK calls (set before numpy loads): on a shared host,
# multi-threaded OpenBLAS SVDs of its (953 x 224) Jacobian took 0.1 to 9 s each where one
# thread takes 16 ms, which would make the baseline look far slower than it is. XLA's CPU
# backend does not use this BLAS.
for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

from arbjax import env as env_lib  # noqa: E402
from arbjax.robot import kinematics  # noqa: E402
from arbjax.rrt_dataset import dataset as ds  # noqa: E402
from arbjax.rrt_dataset import (  # noqa: E402
    files,  # noqa: E402
    optimise,
    rrt,
)
from arbjax.rrt_dataset.config import DatasetConfig  # noqa: E402

try:
    from benchmarks import _common
except ImportError:  # run as a script from the benchmarks folder
    import _common

TARGET = 24000


def _seconds(x: float) -> str:
    return f"{x:,.0f}" if x >= 100 else f"{x:.3g}"


def batched_rate(env, config, batch, repeats):
    core = ds.make_generate_batch(env, config.replace(batch_size=batch))
    keys = ds.problem_keys(jax.random.PRNGKey(0), 0, batch)
    start = time.perf_counter()
    out = jax.block_until_ready(core(keys))
    compile_s = time.perf_counter() - start
    seconds = _common.time_fn(core, keys, repeats=repeats, warmup=0)
    kept = float(np.mean(np.asarray(out.reason) < 0))
    reasons = np.bincount(np.asarray(out.reason) + 1, minlength=len(files.DISCARD_REASONS) + 1)[1:]
    return seconds, compile_s, kept, dict(zip(files.DISCARD_REASONS, reasons.tolist(), strict=True))


def stage_times(env, config, batch, repeats):
    """Seconds per batch of each stage alone: setup + RRT, IK + LM, replay."""
    c = env.config

    def setup(key):
        key_scene, key_goal, key_plan = jax.random.split(key, 3)
        scene = env.sample_scene(key_scene)
        goal = jax.random.randint(key_goal, (), 0, c.num_goals)
        return scene, goal, env.reset_to(scene, goal), key_plan

    def plan(key):
        scene, goal, state, key_plan = setup(key)
        return rrt.plan(env, scene, state.data.qpos, state.obs.gripper_pos, goal, key_plan, config).path_xy

    def optimise_path(key, path_xy):
        scene, goal, state, _ = setup(key)
        init = optimise.initial_trajectory(env, config, state.data.qpos,
                                           rrt.resample(path_xy, config.waypoints))
        problem = optimise.Problem(scene=scene, goal_index=goal, start_xy=state.obs.gripper_pos,
                                   goal_xy=scene.goal_pos[goal], home_qpos=state.data.qpos)
        return optimise.gauss_newton(env, config, problem, init).qpos

    def replay(key, qpos):
        _, _, state, _ = setup(key)
        xy = jax.vmap(lambda q: kinematics.forward_kinematics(env.arm, q).tool_pos[:2])(qpos)
        ref = rrt.points_at_arclength(xy, jnp.arange(c.episode_length + 1) * (config.speed * c.dt))
        return ds.replay(env, state, ref).action

    keys = ds.problem_keys(jax.random.PRNGKey(0), 0, batch)
    f_plan, f_opt, f_rep = (jax.jit(jax.vmap(f)) for f in (plan, optimise_path, replay))
    paths = f_plan(keys)
    qpos = f_opt(keys, paths)
    return {
        "RRT (incl. scene + reset IK)": _common.time_fn(f_plan, keys, repeats=repeats, warmup=1),
        "IK init + LM": _common.time_fn(f_opt, keys, paths, repeats=repeats, warmup=1),
        "env replay": _common.time_fn(f_rep, keys, qpos, repeats=repeats, warmup=1),
    }


def make_sequential(env, config):
    """The per-problem baseline: jitted single-problem RRT, scipy LSQ, jitted replay."""
    c = env.config

    @jax.jit
    def setup_and_plan(key):
        key_scene, key_goal, key_plan = jax.random.split(key, 3)
        scene = env.sample_scene(key_scene)
        goal = jax.random.randint(key_goal, (), 0, c.num_goals)
        state = env.reset_to(scene, goal)
        plan = rrt.plan(env, scene, state.data.qpos, state.obs.gripper_pos, goal, key_plan, config)
        init = optimise.initial_trajectory(
            env, config, state.data.qpos, rrt.resample(plan.path_xy, config.waypoints))
        problem = optimise.Problem(scene=scene, goal_index=goal, start_xy=state.obs.gripper_pos,
                                   goal_xy=scene.goal_pos[goal], home_qpos=state.data.qpos)
        return state, plan.found, init, problem

    shape = (config.waypoints, 7)
    fun = jax.jit(lambda x, p: optimise.residuals(env, config, p, x.reshape(shape)))
    jac = jax.jit(jax.jacfwd(lambda x, p: optimise.residuals(env, config, p, x.reshape(shape))))

    @jax.jit
    def replay(state, qpos, goal):
        xy = jax.vmap(lambda q: kinematics.forward_kinematics(env.arm, q).tool_pos[:2])(qpos)
        ref = rrt.points_at_arclength(xy, jnp.arange(c.episode_length + 1) * (config.speed * c.dt))
        run = ds.replay(env, state, ref)
        metrics, done = run.metrics, run.done
        valid = jnp.concatenate([jnp.ones(1, bool), jnp.cumsum(done)[:-1] == 0])
        ok = (~jnp.any(valid & (metrics["collision"] > 0))) & jnp.any(valid & (metrics["goal_reached"] > 0))
        return ok

    lo = np.tile(np.asarray(env.arm.joint_range[:, 0]), config.waypoints)
    hi = np.tile(np.asarray(env.arm.joint_range[:, 1]), config.waypoints)

    def solve(key):
        t0 = time.perf_counter()
        state, found, init, problem = jax.block_until_ready(setup_and_plan(key))
        t1 = time.perf_counter()
        x0 = np.clip(np.asarray(init, np.float64).ravel(), lo + 1e-6, hi - 1e-6)
        res = scipy.optimize.least_squares(
            lambda x: np.asarray(fun(jnp.asarray(x, jnp.float32), problem), np.float64),
            x0, jac=lambda x: np.asarray(jac(jnp.asarray(x, jnp.float32), problem), np.float64),
            bounds=(lo, hi), method="trf", max_nfev=config.gn_iterations + 1)
        t2 = time.perf_counter()
        ok = replay(state, jnp.asarray(res.x.reshape(shape), jnp.float32), problem.goal_index)
        ok = bool(found) and bool(ok)
        return ok, res.nfev, (t1 - t0, t2 - t1, time.perf_counter() - t2)

    return solve


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--batch-sizes", default="64,256")
    parser.add_argument("--baseline", type=int, default=8, help="problems for the sequential baseline")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--full", type=int, default=0, help="also time generate(N) end to end")
    parser.add_argument("--stages", action="store_true",
                        help="also time each stage alone at the largest batch size")
    parser.add_argument("--results", default=None, help="results folder (default benchmarks/results)")
    parser.add_argument("--no-append", action="store_true")
    args = parser.parse_args()

    env = env_lib.BaxterReach()
    config = DatasetConfig()
    print(_common.device_description(), flush=True)
    rows = []
    best = 0.0
    for batch in [int(b) for b in args.batch_sizes.split(",")]:
        seconds, compile_s, kept, reasons = batched_rate(env, config, batch, args.repeats)
        rate = batch / seconds
        best = max(best, rate * kept)
        print(f"B={batch}: {seconds:.3f} s per batch (compile {compile_s:.1f} s), kept {kept:.1%}, "
              f"discarded {reasons}", flush=True)
        rows.append([f"batched JAX, B={batch:,}", f"{rate:,.1f}", f"{rate * kept:,.1f}",
                     f"{kept:.1%}", _seconds(TARGET / (rate * kept)), f"{compile_s:.0f}"])

    if args.stages:
        batch = max(int(b) for b in args.batch_sizes.split(","))
        with jax.default_matmul_precision("highest"):  # as make_generate_batch traces
            stages = stage_times(env, config, batch, args.repeats)
        for name, seconds in stages.items():
            print(f"stage {name}: {seconds:.3f} s per batch of {batch}", flush=True)
            rows.append([f"stage alone: {name}, B={batch:,}", f"{batch / seconds:,.1f}", "", "",
                         "", "-"])

    if args.baseline > 0:
        solve = make_sequential(env, config)
        for i in range(2):  # compile, then one more untimed problem
            solve(jax.random.PRNGKey(10_000 + i))
        keys = ds.problem_keys(jax.random.PRNGKey(0), 0, args.baseline)
        results, times = [], []
        for k in keys:
            start = time.perf_counter()
            results.append(solve(k))
            times.append(time.perf_counter() - start)
        seconds = float(np.median(times))  # the host is shared: the median resists a busy spell
        rate = 1.0 / seconds
        kept = np.mean([r[0] for r in results])
        nfev = np.mean([r[1] for r in results])
        stages = np.median([r[2] for r in results], axis=0)
        print(f"sequential: median {seconds:.3f} s per problem (RRT + IK {stages[0]:.3f}, "
              f"least_squares {stages[1]:.3f}, replay {stages[2]:.3f}; all {np.round(times, 2)}), "
              f"kept {kept:.1%}, mean nfev {nfev:.1f}", flush=True)
        rows.append([f"sequential baseline ({args.baseline} problems)", f"{rate:,.2f}",
                     f"{rate * kept:,.2f}", f"{kept:.1%}",
                     _seconds(TARGET / max(rate * kept, 1e-9)), "-"])
        rows.append(["speed-up of the best batched row", "", f"{best / max(rate * kept, 1e-9):,.0f}x",
                     "", "", ""])

    if args.full > 0:
        batch = max(int(b) for b in args.batch_sizes.split(","))
        cfg = config.replace(batch_size=batch)
        ds.generate(env, jax.random.PRNGKey(1), 1, cfg)  # compile
        start = time.perf_counter()
        data = ds.generate(env, jax.random.PRNGKey(0), args.full, cfg)
        seconds = time.perf_counter() - start
        kept = data.num_trajectories / data.meta.attempted
        rows.append([f"full generate({args.full:,}), B={batch:,}",
                     f"{data.meta.attempted / seconds:,.1f}", f"{data.num_trajectories / seconds:,.1f}",
                     f"{kept:.1%}", _seconds(TARGET * seconds / data.num_trajectories), "-"])
        print(f"generate({args.full}): {seconds:.2f} s, discarded {dict(data.meta.discarded)}", flush=True)

    table = _common.markdown_table(
        ["pipeline", "problems/s", "kept trajectories/s", "kept", "s for 24K kept", "compile s"], rows)
    print(table)
    notes = (
        f"Default `DatasetConfig()`: RRT tree {config.tree_size}, {config.rrt_iterations} iterations, "
        f"step {config.rrt_step} m, {config.edge_points} IK checks per edge; LM {config.gn_iterations} "
        f"iterations on T = {config.waypoints} waypoints; replay {env.config.episode_length} env steps. "
        f"Batched rows: median of {args.repeats} calls after the compiling one. The baseline (median "
        f"over its problems, after two untimed ones) runs "
        f"scipy `least_squares` (trf, joint-limit bounds, max_nfev {config.gn_iterations + 1}: the "
        f"LM's budget of one Jacobian and one trial cost per iteration) on the same residuals with "
        f"jitted JAX residuals and a jitted dense `jax.jacfwd` Jacobian, LAPACK on one thread "
        f"(OPENBLAS_NUM_THREADS=1, its fastest setting here); compilation is excluded from its time.")
    if hasattr(os, "getloadavg"):
        notes += (f" Host load average (1 min) at the end: {os.getloadavg()[0]:.1f}; on a shared CPU "
                  f"host the CPU rows vary with it.")
    if not args.no_append:
        _common.append_results("rrt_dataset throughput", _common.command_line(), table, notes,
                               path=args.results)


if __name__ == "__main__":
    main()
