"""`python -m arbjax.evaluate --run DIR`: Table 1 and Fig. 3 of the paper for a trained run.

Every rollout of an evaluation is one compiled, vmapped program over users x methods x seeds x
episodes. Methods: the two trained reward variants (Combined, Environment reward), Direct
control (a^S = a^H) and linear policy blending after Dragan & Srinivasa (a^S = alpha a^R_pred +
(1 - alpha) a^H with alpha = (b_max - 1/G) / (1 - 1/G), the prediction's confidence), which the
paper does not have. All methods of one (user, seed, episode) see the same scene and user noise.

Two protocols, each written as Markdown and CSV under `DIR/eval/`:
- `paper`: the best model per method (highest mean return over its last 10 training episodes)
  and 15 randomised episodes per user, reported as in Table 1 (counts out of 15, mean +- std);
- `sound`: every seed, `--episodes` (>= 100 by default) episodes each; means with 95%
  confidence intervals from Student's t over the per-seed means (seeds are the independent
  units).

Figures: `authority.png` (Fig. 3, last two panels), `trajectories.png` (paths, decision points,
polar insets of the mixture, like Fig. 2).

Recorded human (`--recorded DIR`, episodes of `python -m arbjax.teleop`): instead of the
simulated users, each recorded episode's scene and true goal are replayed under every method
and every trained seed, with the person's recorded actions as the user (`users.recorded_action`:
open-loop by time step, the last action held past the recording's end), into
`DIR_RUN/eval/recorded_sound.{csv,md}`, `recorded_episodes.csv` and `recorded_episodes.npz`
(stats and per-step traces, each (1, methods, seeds, episodes, ...)).
"""

from __future__ import annotations

import argparse
import functools
import json
import pathlib
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from arbjax import compilation, vonmises
from arbjax import env as env_lib
from arbjax.errors import UsageError, check_writable_folder, run_cli, write_atomic
from arbjax.report import figure_data
from arbjax.report.figures import plot_authority, plot_trajectories
from arbjax.report.tables import (
    Evaluation,
    paper_markdown,
    paper_rows,
    sound_markdown,
    sound_rows,
    write_csv,
)
from arbjax.run import exported
from arbjax.run import folder as runs
from arbjax.run.program import Program
from arbjax.task import arbitration, users
from arbjax.task.methods import LEARNED, METHODS, method_action


def score_entropy(scores: jax.Array) -> jax.Array:
    """Entropy of the goal scores over the last axis, divided by log G (1: uniform, 0: certain)."""
    p = jnp.clip(scores, 1e-12, 1.0)
    return -jnp.sum(p * jnp.log(p), -1) / np.log(scores.shape[-1])


def subpolicy_spread(sub_actions: jax.Array) -> jax.Array:
    """Largest angle (degrees) between two goals' sub-policy directions: (..., G, 2) -> (...)."""
    u = sub_actions / jnp.maximum(jnp.linalg.norm(sub_actions, axis=-1, keepdims=True), 1e-9)
    cos = jnp.einsum("...gi,...hi->...gh", u, u)
    return jnp.degrees(jnp.arccos(jnp.clip(jnp.min(cos, (-2, -1)), -1.0, 1.0)))


def episode_stats(trace: dict[str, jax.Array], success: jax.Array, dt: float) -> dict[str, jax.Array]:
    """Table 1 metrics of one episode from its per-step trace (pure).

    Args:
      trace: per step t (leading axis T): `pos` and `next_pos` (2,) gripper before and after
        the step (m), `alive` (1 while the episode runs), `collision` and `boundary` (0/1
        after the step), `multimodal` (FVMM verdict at s_t).
      success: 1 if the episode ended by reaching the true goal.
      dt: control period (s).
    """
    alive = trace["alive"]
    step = jnp.sqrt(jnp.sum((trace["next_pos"] - trace["pos"]) ** 2, -1) + 1e-18)
    steps = jnp.sum(alive)
    collision_steps = jnp.sum(alive * trace["collision"])
    return {
        "success": success,
        "travel_cm": 100.0 * jnp.sum(alive * step),
        "collision": (collision_steps > 0).astype(jnp.float32),
        "collision_steps": collision_steps,
        "boundary": (jnp.sum(alive * trace["boundary"]) > 0).astype(jnp.float32),
        "time_to_goal_s": jnp.where(success > 0, steps * dt, jnp.nan),
        "steps": steps,
        "decision_fraction": jnp.sum(trace["multimodal"] * alive) / jnp.maximum(steps, 1.0),
    }


def make_rollout(arb_env: arbitration.ArbitrationEnv, extras: bool = False):
    """rollout(actor_params, method, user, key) -> (episode stats, per-step trace); pure.

    With `extras`, a third output: the episode's start (`scene`, `true_goal`) and at every s_t
    the sub-policy actions (`sub_actions`, (T, G, 2), normalised) and goal scores (`scores`),
    from which the trajectory figure draws its mixtures (`report.figure_data`).
    """
    actor = arbitration.actor_for(arb_env)
    g = arb_env.num_goals
    horizon = arb_env.env.config.episode_length
    dt = arb_env.env.config.dt

    def act(params, method, s):
        return method_action(method, actor.apply(params, s.obs), s.obs, s.user_action, g)

    def rollout(params, method, user, key):
        s = arb_env.reset_with_user(key, user)

        def body(s, _):
            a = act(params, method, s)
            nxt = arb_env.step(s, a)
            alive = 1.0 - s.done
            nxt = env_lib.hold_when_done(s, nxt)
            trace = {"pos": s.base.obs.gripper_pos, "next_pos": nxt.base.obs.gripper_pos, "alive": alive,
                     "sub_actions": s.sub_actions, "scores": s.scores, "dist_human": nxt.metrics["dist_to_human"],
                     "dist_predicted": nxt.metrics["dist_to_predicted"],
                     "collision": nxt.metrics["collision"], "boundary": nxt.metrics["boundary"]}
            return nxt, trace

        final, trace = jax.lax.scan(body, s, None, length=horizon)
        # The FVMM verdict at every s_t, for the whole episode at once after the loop (as the
        # training program's relabelling does), not on the sequential path of each step.
        sub, scores = trace.pop("sub_actions"), trace.pop("scores")
        trace["multimodal"] = vonmises.is_decision_point(sub, scores, arb_env.vonmises_config)
        trace["score_entropy"] = score_entropy(scores)
        trace["spread_deg"] = subpolicy_spread(sub)
        success = final.base.metrics["goal_reached"] * final.base.info["terminated"]
        if extras:
            start = {"scene": s.base.info["scene"], "true_goal": s.base.info["true_goal"], "sub_actions": sub,
                     "scores": scores}
            return episode_stats(trace, success, dt), trace, start
        return episode_stats(trace, success, dt), trace

    return rollout


@functools.lru_cache(maxsize=8)
def _compiled_rollout(arb_env: arbitration.ArbitrationEnv, keep_trace: bool = True, figure: bool = False):
    """The rollouts of an evaluation as one program, one per env (and outputs) so that the calls
    of an evaluation (the paper protocol once per method) share its compile cache: vmapped over
    actors (one per method and seed), and for each actor over its rollouts (users x episodes),
    which share its parameters, so the actor runs as matrix products over the rollouts rather
    than one per rollout with per-rollout weights.

    Each actor's parameters are picked from the run's inside it; the rollouts' keys are
    `episode_keys`'. `keep_trace`: the per-step traces are outputs; `figure`: so are the extras
    (`make_rollout`) of the trajectory figure's episode, the one `grid["figure"]` names (actor,
    rollout).
    """
    rollouts = jax.vmap(jax.vmap(make_rollout(arb_env, extras=figure), in_axes=(None, None, 0, 0)),
                        in_axes=(0, 0, 0, 0))

    def program(actor_params, grid, keys):
        params = jax.tree_util.tree_map(lambda x: x[grid["program"]], actor_params)
        users = jnp.broadcast_to(grid["user"], keys.shape[:2])
        out = rollouts(params, grid["method"], users, keys)
        stats, trace = out[0], (out[1] if keep_trace else None)
        if not figure:
            return stats, trace
        actor, rollout = grid["figure"][0], grid["figure"][1]
        return stats, trace, jax.tree_util.tree_map(lambda x: x[actor, rollout], out[2])

    return jax.jit(program)


@jax.jit
def episode_keys(key: jax.Array, grid: dict[str, jax.Array]) -> jax.Array:
    """(actors, rollouts) keys of an evaluation, one small program: common random numbers, the
    key depends on (user, seed, episode), not on the method."""
    fold = jax.vmap(jax.vmap(lambda u, s, e: jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(key, u), s), e),
                             in_axes=(0, None, 0)), in_axes=(None, 0, None))
    return fold(grid["user_position"], grid["seed"], grid["episode"])


_EXECUTABLES: dict[Any, Any] = {}


def _executable(arb_env: arbitration.ArbitrationEnv, args: tuple, keep_trace: bool, figure: bool) -> Any:
    """The evaluation program compiled for these arguments' shapes, once per env, outputs and
    shapes, with a line saying so (`arbjax.compilation`)."""
    shapes = jax.tree_util.tree_map(lambda x: (np.shape(x), jnp.result_type(x)), args)
    key = (arb_env, keep_trace, figure, str(jax.tree_util.tree_structure(args)), str(shapes))
    if key not in _EXECUTABLES:
        if len(_EXECUTABLES) > 16:
            _EXECUTABLES.clear()
        rollouts = args[1]["method"].size * args[1]["user"].size
        _EXECUTABLES[key] = exported.compile_exported(
            f"evaluation program ({rollouts} rollouts)", _compiled_rollout(arb_env, keep_trace, figure), args,
            key=("evaluation", keep_trace, figure, exported.env_key(arb_env)))
    return _EXECUTABLES[key]


def run_evaluation(arb_env, actor_params, variants, users, methods, seeds, episodes, key, keep_trace=True,
                   seed_index=None, figure: tuple[str, str] | None = None):
    """Rolls out users x methods x seeds x episodes in one compiled call.

    Args:
      actor_params: the trained actors stacked over programs (variant-major, seeds inner).
      variants: the run's variant names, the order of `actor_params`.
      key: the evaluation's PRNG key (`jax.random.PRNGKey`).
      seed_index: which trained seeds to evaluate (default all `seeds`).
      figure: (user, method): the returned `Evaluation.figure` is the trajectory figure's data
        (`report.figure_data`) of that user's first episode of the first seed under that method.
    """
    args, (m_n, s_n, u_n) = _evaluation_args(arb_env, actor_params, variants, users, methods, seeds, episodes, key,
                                             seed_index, figure)
    out = _executable(arb_env, args, keep_trace, figure is not None)(*args)

    def arrange(x):  # (M S, U E, ...) -> (U, M, S, E, ...)
        x = np.asarray(x).reshape((m_n, s_n, u_n, episodes) + x.shape[2:])
        return np.moveaxis(x, 2, 0)

    stats = {k: arrange(v) for k, v in out[0].items()}
    trace = {k: arrange(v) for k, v in out[1].items()} if keep_trace else None
    fig = None
    if figure is not None:
        fig = {"user": figure[0], "method": figure[1],
               **jax.tree_util.tree_map(np.asarray, figure_data.episode_figure(out[2], arb_env.vonmises_config))}
    return Evaluation(tuple(users), tuple(methods), s_n, episodes, stats, trace, fig)


def lower_evaluation(arb_env, actor_params, variants, users, methods, seeds, episodes,
                     platforms: tuple[str, ...] | None = None, figure: tuple[str, str] | None = None):
    """`run_evaluation`'s program, lowered (`jax.stages.Lowered`) for `platforms`; `actor_params`
    may be shapes (`jax.ShapeDtypeStruct`)."""
    args, _ = _evaluation_args(arb_env, actor_params, variants, users, methods, seeds, episodes,
                               np.zeros(2, np.uint32), None, figure, shapes_only=True)
    jitted = _compiled_rollout(arb_env, True, figure is not None)
    return jitted.lower(*args) if platforms is None else jitted.trace(*args).lower(lowering_platforms=platforms)


def _evaluation_args(arb_env, actor_params, variants, users, methods, seeds, episodes, key, seed_index, figure=None,
                     shapes_only=False):
    """The evaluation program's arguments (the run's actors, the grid of index arrays, the
    rollouts' keys) and (methods, seeds, users) counts. The arrays are made in numpy and placed;
    the keys are `episode_keys`' (their shapes alone with `shapes_only`)."""
    seed_index = np.arange(seeds) if seed_index is None else np.asarray(seed_index)
    method_ids, program = [], []
    for m in methods:
        method_ids.append(METHODS.index(m))
        variant = m if m in variants else variants[0]
        program.append(variants.index(variant))
    u_n, m_n, s_n = len(users), len(methods), len(seed_index)
    user_ids = np.asarray([arb_env.user_names.index(u) for u in users])
    # Actors: one per (method, seed); rollouts of each: (user, episode).
    actors = np.stack(np.meshgrid(np.arange(m_n), np.arange(s_n), indexing="ij"), -1).reshape(-1, 2)
    runs = np.stack(np.meshgrid(np.arange(u_n), np.arange(episodes), indexing="ij"), -1).reshape(-1, 2)
    grid = {"program": np.asarray(program)[actors[:, 0]] * seeds + seed_index[actors[:, 1]],
            "method": np.asarray(method_ids)[actors[:, 0]], "seed": seed_index[actors[:, 1]],
            "user_position": runs[:, 0], "user": user_ids[runs[:, 0]], "episode": runs[:, 1]}
    if figure is not None:  # (actor, rollout) of the method's first seed and the user's first episode
        grid["figure"] = np.asarray([methods.index(figure[1]) * s_n, users.index(figure[0]) * episodes])
    grid = jax.device_put({k: v.astype(np.int32) for k, v in grid.items()})
    if isinstance(key, jax.Array) and jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    key = jax.device_put(np.asarray(key))
    keys = jax.eval_shape(episode_keys, key, grid) if shapes_only else episode_keys(key, grid)
    return (actor_params, grid, keys), (m_n, s_n, u_n)


def make_recorded_rollout(env: env_lib.BaxterReach, policy):
    """rollout(actor_pair, method, scene, true_goal, actions, length) -> (stats, trace); pure.

    The recorded human drives the human-in-the-loop step of `arbjax.teleop.core` (the step the
    teleoperation server runs) from the recorded scene; `actor_pair` stacks the Combined and
    Environment-reward actors; `actions` (H, 2) are the recorded actions padded to the
    episode length H, `length` the recorded steps.
    """
    from arbjax.teleop import core

    task = core.make(env, policy)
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


def run_recorded_evaluation(env, policy, actor_params, variants, seeds, methods, evalset,
                            seed_index=None) -> Evaluation:
    """Replays recorded episodes under methods x seeds in one compiled call (user "recorded").

    Args:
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
    fn = jax.jit(jax.vmap(make_recorded_rollout(env, policy)))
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


# ------------------------------------------------------------------ CLI
def source_line(checkpoint: pathlib.Path, episodes_done: int, episodes_planned: int) -> str:
    """Which agents an evaluation's tables are of: the checkpoint, and how much of its run it saw."""
    line = f"Agents: checkpoint {checkpoint}, after {episodes_done} of the run's {episodes_planned} training episodes"
    if episodes_done < episodes_planned:
        line += " (warning: the run stopped early; --resume with python -m arbjax.train finishes it)"
    return line + "."


@functools.partial(jax.jit, static_argnums=0)
def protocol_keys(seed: int) -> tuple[jax.Array, jax.Array]:
    """The sound protocol's key `PRNGKey(seed)` and the paper protocol's, `fold_in(that, 7)`, as
    one small program."""
    key = jax.random.PRNGKey(seed)
    return key, jax.random.fold_in(key, 7)


def figure_of(methods: tuple[str, ...]) -> tuple[str, str]:
    """(user, method) of trajectories.png's episode: Noisy 0.5 under Combined (else the first method)."""
    return "noisy_0.5", "combined" if "combined" in methods else methods[0]


def main(argv: list[str] | None = None, program: Program | None = None) -> int:
    """The command line; `program`: the run's `Program` when the caller has built it (the main
    job, `arbjax.train`), so that nothing of it is built twice."""
    return run_cli(lambda: _main(argv, program))


def _main(argv: list[str] | None, program: Program | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m arbjax.evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="run folder written by python -m arbjax.train")
    parser.add_argument("--episodes", type=int, default=None,
                        help="episodes per seed and user for the sound protocol (default: the run's eval_episodes)")
    parser.add_argument("--paper-episodes", type=int, default=15)
    parser.add_argument("--seed", type=int, default=1234,
                        help="PRNG seed of the evaluation episodes (1234: the held-out ones docs/results.md reports; "
                             "another seed gives validation episodes to choose options on)")
    parser.add_argument("--out", default=None, help="output folder (default: RUN/eval)")
    parser.add_argument("--recorded", default=None, metavar="DIR",
                        help="evaluate on episodes recorded by python -m arbjax.teleop (folder of episode_*.npz) "
                             "instead of the simulated users")
    parser.add_argument("--no-compile-cache", action="store_true",
                        help="do not keep compiled programs in the persistent cache (arbjax.compilation)")
    parser.add_argument("--include-aborted", action="store_true",
                        help="with --recorded: keep the episodes the person abandoned (left out by default)")
    args = parser.parse_args(argv)

    run_dir = pathlib.Path(args.run)
    try:
        config = runs.read_config(run_dir)
    except UsageError as err:
        raise UsageError(f"--run={args.run}: {err}") from None
    episodes = config.eval_episodes if args.episodes is None else args.episodes
    if episodes < 2:
        raise UsageError(f"--episodes={episodes}: must be >= 2")
    if args.paper_episodes < 2:
        raise UsageError(f"--paper-episodes={args.paper_episodes}: must be >= 2")
    if not runs.checkpoints(run_dir):
        raise UsageError(f"--run={args.run}: no finished checkpoint in {run_dir / 'checkpoints'}")
    runs.read_metrics(run_dir)  # a damaged metrics file is found now, not after the rollouts
    out = run_dir / "eval" if args.out is None else pathlib.Path(args.out)
    check_writable_folder(out, "--run" if args.out is None else "--out")
    if args.recorded is not None:
        from arbjax.teleop import recording

        if not recording.episode_files(args.recorded):  # before the program is built
            raise UsageError(f"--recorded={args.recorded}: no recorded episodes (episode_*.npz) there")
    try:
        compilation.enable_cache(not args.no_compile_cache)
    except ValueError as err:
        raise UsageError(str(err)) from None
    t0 = time.time()
    if program is None or program.config != config:
        try:
            program = Program(config)
        except ValueError as err:  # the run's sub-policy folder
            raise UsageError(f"--run={args.run}: {err}") from None
    state, done, checkpoint = runs.restore_latest(run_dir, program.state_shape())
    source = source_line(checkpoint, done, config.ddpg.num_episodes)
    print(source)
    eval_env = program.arbitration_env(arbitration.EVAL_USERS)
    methods = tuple(m for m in METHODS if m in config.variants or m not in LEARNED)
    key, paper_key = protocol_keys(args.seed)
    if args.recorded is not None:
        c = program.env.config
        try:
            evalset = recording.load_evaluation_set(args.recorded, c.episode_length, c.dt, c.max_speed,
                                                    num_goals=c.num_goals, include_aborted=args.include_aborted)
        except ValueError as err:
            raise UsageError(f"--recorded={args.recorded}: {err}") from None
        out.mkdir(parents=True, exist_ok=True)
        ev = run_recorded_evaluation(program.env, program.policy, state.actor_params, config.variants,
                                     config.seeds, methods, evalset)
        rows = sound_rows(ev)
        write_csv(rows, out / "recorded_sound.csv")
        write_atomic(out / "recorded_sound.md", f"{source}\n\n{sound_markdown(rows)}")
        write_csv(recorded_episode_rows(ev, evalset), out / "recorded_episodes.csv")
        np.savez_compressed(out / "recorded_episodes.npz", files=np.asarray(evalset.files),
                            methods=np.asarray(ev.methods), **{f"stats_{k}": v for k, v in ev.stats.items()},
                            **{f"trace_{k}": v for k, v in ev.trace.items()})
        print(sound_markdown(rows))
        print(f"{len(evalset.files)} recorded episodes x {config.seeds} seeds; wrote {out} ({time.time() - t0:.1f} s)")
        return 0
    out.mkdir(parents=True, exist_ok=True)

    ev = run_evaluation(eval_env, state.actor_params, config.variants, arbitration.EVAL_USERS, methods,
                        config.seeds, episodes, key, figure=figure_of(methods))
    rows = sound_rows(ev)
    write_csv(rows, out / "table1_sound.csv")
    write_atomic(out / "table1_sound.md", f"{source}\n\n{sound_markdown(rows)}")
    np.savez_compressed(out / "episodes_sound.npz", **{f"stats_{k}": v for k, v in ev.stats.items()})
    plot_authority(ev, out / "authority.png")
    plot_trajectories(program.env.config, ev, out / "trajectories.png")

    # Paper protocol: best model per learned method, 15 episodes; baselines use seed 0's scenes.
    best = runs.best_seeds(run_dir, config.variants, config.seeds, upto=done)
    paper_tables = []
    for m in methods:
        seed = best.get(m, 0)
        ev_m = run_evaluation(eval_env, state.actor_params, config.variants, arbitration.EVAL_USERS, (m,),
                              config.seeds, args.paper_episodes, paper_key, keep_trace=False,
                              seed_index=[seed])
        paper_tables.append(paper_rows(ev_m))
    prow = [r for ui in range(len(arbitration.EVAL_USERS)) for t in paper_tables for r in t[ui:ui + 1]]
    write_csv(prow, out / "table1_paper.csv")
    write_atomic(out / "table1_paper.md", f"{source}\n\n{paper_markdown(prow)}")
    elapsed = time.time() - t0
    write_atomic(out / "summary.json", json.dumps({
        "checkpoint": str(checkpoint), "episodes_trained": done, "episodes_planned": config.ddpg.num_episodes,
        "episodes_per_seed": episodes, "paper_episodes": args.paper_episodes, "seed": args.seed,
        "best_seeds": best, "seconds": elapsed, "device": str(jax.devices()[0].device_kind)}, indent=2))
    print(sound_markdown(rows))
    print(source)
    print(f"wrote {out} ({elapsed:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
