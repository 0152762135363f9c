"""Recorded human episodes (`python -m arbjax.teleop`) replayed under every method in one
compiled call (`run_recorded_evaluation`): the recorded actions drive the human-in-the-loop
step the teleoperation server runs, from the recorded scene. `python -m arbjax.evaluate
--recorded DIR` writes their tables."""

from __future__ import annotations

import functools
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from arbjax import compilation
from arbjax import env as env_lib
from arbjax.report.tables import Evaluation
from arbjax.run.rollouts import episode_stats
from arbjax.task import users
from arbjax.task.methods import METHODS


def make_recorded_rollout(task):
    """rollout(actor_pair, method, scene, true_goal, actions, length) -> (stats, trace); pure.

    The recorded human drives the human-in-the-loop step of `arbjax.teleop.core` (the step the
    teleoperation server runs, with every option of the run's `task`) from the recorded scene; `actor_pair` stacks the Combined and
    Environment-reward actors; `actions` (H, 2) are the recorded actions padded to the
    episode length H, `length` the recorded steps.
    """
    from arbjax.teleop import core

    env = task.env
    task = core.make(task)
    horizon, dt = env.config.episode_length, env.config.dt

    def rollout(actor_pair, method, scene, true_goal, actions, length):
        s = task.reset_to(scene, true_goal)

        def body(s, t):
            nxt, rec = task.step(actor_pair, s, users.recorded_action(actions, length, t), method)
            alive = 1.0 - s.done
            nxt = env_lib.hold_when_done(s, nxt)
            trace = {"pos": s.base.obs.gripper_pos, "next_pos": nxt.base.obs.gripper_pos, "alive": alive,
                     "multimodal": rec["multimodal"], "dist_human": rec["dist_to_human"],
                     "dist_predicted": rec["dist_to_predicted"], "collision": rec["collision"],
                     "boundary": rec["boundary"]}
            return nxt, trace

        final, trace = jax.lax.scan(body, s, jnp.arange(horizon))
        success = final.base.metrics["goal_reached"] * final.base.info["terminated"]
        return episode_stats(trace, success, dt), trace

    return rollout


def run_recorded_evaluation(task, actor_params, variants, seeds, methods, evalset,
                            seed_index=None) -> Evaluation:
    """Replays recorded episodes under methods x seeds in one compiled call (user "recorded").

    Args:
      task: the run's `ArbitrationEnv` (its env, sub-policy, predictor, decision test and actor).
      actor_params: the trained actors stacked over programs (variant-major, seeds inner).
      variants: the run's variant names; a learned method whose variant the run lacks uses
        the first variant's actors, as `run_evaluation` does.
      evalset: an `arbjax.teleop.recording.EvaluationSet`.

    Returns:
      An `Evaluation` with users ("recorded",), stats (1, M, S, E) and the trace.
    """
    seed_index = np.arange(seeds) if seed_index is None else np.asarray(seed_index)
    e_n = len(evalset.files)
    grid = np.stack(np.meshgrid(np.arange(len(methods)), np.arange(len(seed_index)), np.arange(e_n),
                                indexing="ij"), -1).reshape(-1, 3)
    seed = seed_index[grid[:, 1]]

    def program(variant):
        v = variant if variant in variants else variants[0]
        return variants.index(v) * seeds + seed

    pair = np.stack([program("combined"), program("env")], 1)  # (N, 2)
    # The program's inputs gathered in numpy (no XLA program before the one compiled call).
    params = jax.tree_util.tree_map(lambda x: np.asarray(x)[pair], actor_params)
    e = grid[:, 2]
    f32 = functools.partial(np.asarray, dtype=np.float32)
    scene = env_lib.Scene(goal_pos=f32(evalset.goal_pos[e]), obstacle_pos=f32(evalset.obstacle_pos[e]),
                          obstacle_radius=f32(evalset.obstacle_radius[e]), start_pos=f32(evalset.start_pos[e]))
    method_ids = np.asarray([METHODS.index(m) for m in methods], np.int32)[grid[:, 0]]
    fn = compilation.jit(jax.vmap(make_recorded_rollout(task)))
    stats, trace = fn(params, method_ids, scene, np.asarray(evalset.true_goal[e], np.int32),
                      f32(evalset.human_action[e]), np.asarray(evalset.length[e], np.int32))
    shape = (1, len(methods), len(seed_index), e_n)
    stats = {k: np.asarray(v).reshape(shape) for k, v in stats.items()}
    trace = {k: np.asarray(v).reshape(shape + v.shape[1:]) for k, v in trace.items()}
    return Evaluation(("recorded",), tuple(methods), len(seed_index), e_n, stats, trace)


def recorded_episode_rows(ev: Evaluation, evalset) -> list[dict[str, Any]]:
    """Per recorded episode: how it went live, and each method's replay (mean over seeds)."""
    rows = []
    for i, f in enumerate(evalset.files):
        row = {"file": pathlib.Path(f).name, "live_method": evalset.methods[i], "live_outcome": evalset.outcomes[i],
               "recorded_steps": int(evalset.length[i])}
        for mi, m in enumerate(ev.methods):
            row[f"{m}_success"] = float(ev.stats["success"][0, mi, :, i].mean())
            row[f"{m}_collision"] = float(ev.stats["collision"][0, mi, :, i].mean())
        rows.append(row)
    return rows
