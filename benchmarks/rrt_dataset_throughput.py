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
        [--full 0] [--no-append]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from arbjax import env as env_lib
from arbjax import kinematics
from arbjax.rrt_dataset import dataset as ds
from arbjax.rrt_dataset import optimise, rrt
from arbjax.rrt_dataset.config import DatasetConfig

try:
    from benchmarks import _common
except ImportError:  # run as a script from the benchmarks folder
    import _common

TARGET = 24000


def batched_rate(env, config, batch, repeats):
    core = ds.make_generate_batch(env, config.replace(batch_size=batch))
    keys = ds.problem_keys(jax.random.PRNGKey(0), 0, batch)
    start = time.perf_counter()
    out = jax.block_until_ready(core(keys))
    compile_s = time.perf_counter() - start
    seconds = _common.time_fn(core, keys, repeats=repeats, warmup=0)
    kept = float(np.mean(np.asarray(out.reason) < 0))
    reasons = np.bincount(np.asarray(out.reason) + 1, minlength=len(ds.DISCARD_REASONS) + 1)[1:]
    return seconds, compile_s, kept, dict(zip(ds.DISCARD_REASONS, reasons.tolist()))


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
        _, _, _, metrics, _, done = ds.replay(env, state, ref)
        valid = jnp.concatenate([jnp.ones(1, bool), jnp.cumsum(done)[:-1] == 0])
        ok = (~jnp.any(valid & (metrics["collision"] > 0))) & jnp.any(valid & (metrics["goal_reached"] > 0))
        return ok

    lo = np.tile(np.asarray(env.arm.joint_range[:, 0]), config.waypoints)
    hi = np.tile(np.asarray(env.arm.joint_range[:, 1]), config.waypoints)

    def solve(key):
        state, found, init, problem = setup_and_plan(key)
        x0 = np.clip(np.asarray(init, np.float64).ravel(), lo + 1e-6, hi - 1e-6)
        res = scipy.optimize.least_squares(
            lambda x: np.asarray(fun(jnp.asarray(x, jnp.float32), problem), np.float64),
            x0, jac=lambda x: np.asarray(jac(jnp.asarray(x, jnp.float32), problem), np.float64),
            bounds=(lo, hi), method="trf", max_nfev=4 * config.gn_iterations)
        ok = replay(state, jnp.asarray(res.x.reshape(shape), jnp.float32), problem.goal_index)
        return bool(found) and bool(ok), res.nfev

    return solve


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--batch-sizes", default="64,256")
    parser.add_argument("--baseline", type=int, default=8, help="problems for the sequential baseline")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--full", type=int, default=0, help="also time generate(N) end to end")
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
                     f"{kept:.1%}", f"{TARGET / (rate * kept):,.0f}", f"{compile_s:.0f}"])

    if args.baseline > 0:
        solve = make_sequential(env, config)
        solve(jax.random.PRNGKey(10_000))  # compile
        keys = ds.problem_keys(jax.random.PRNGKey(0), 0, args.baseline)
        start = time.perf_counter()
        results = [solve(k) for k in keys]
        seconds = time.perf_counter() - start
        rate = args.baseline / seconds
        kept = np.mean([r[0] for r in results])
        nfev = np.mean([r[1] for r in results])
        print(f"sequential: {seconds / args.baseline:.3f} s per problem, kept {kept:.1%}, "
              f"mean nfev {nfev:.1f}", flush=True)
        rows.append([f"sequential baseline ({args.baseline} problems)", f"{rate:,.2f}",
                     f"{rate * kept:,.2f}", f"{kept:.1%}",
                     f"{TARGET / max(rate * kept, 1e-9):,.0f}", "-"])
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
                     f"{kept:.1%}", f"{TARGET * seconds / data.num_trajectories:,.1f}", "-"])
        print(f"generate({args.full}): {seconds:.2f} s, discarded {dict(data.meta.discarded)}", flush=True)

    table = _common.markdown_table(
        ["pipeline", "problems/s", "kept trajectories/s", "kept", "s for 24K kept", "compile s"], rows)
    print(table)
    notes = (
        f"Default `DatasetConfig()`: RRT tree {config.tree_size}, {config.rrt_iterations} iterations, "
        f"step {config.rrt_step} m, {config.edge_points} IK checks per edge; LM {config.gn_iterations} "
        f"iterations on T = {config.waypoints} waypoints; replay {env.config.episode_length} env steps. "
        f"Batched rows: median of {args.repeats} calls after the compiling one. The baseline runs "
        f"scipy `least_squares` (trf, max_nfev {4 * config.gn_iterations}) on the same residuals with "
        f"a jitted dense `jax.jacfwd` Jacobian; compilation is excluded from its time.")
    if not args.no_append:
        _common.append_results("rrt_dataset throughput", _common.command_line(), table, notes)


if __name__ == "__main__":
    main()
