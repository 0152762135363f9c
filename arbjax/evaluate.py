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
import csv
import dataclasses
import functools
import io
import json
import math
import pathlib
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from arbjax import arbitration, compilation, runs, users, vonmises
from arbjax import env as env_lib
from arbjax import intent as intent_lib
from arbjax.errors import UsageError, check_writable_folder, run_cli, write_atomic
from arbjax.methods import LEARNED, METHOD_LABELS, METHODS, method_action
from arbjax.program import Program

USER_LABELS = {"noisy_0.5": "Noisy 0.5", "noisy_1.0": "Noisy 1.0", "straight": "Straight", "biased": "Biased",
               "laggy": "Laggy", "noop": "Noop-switching", "recorded": "Recorded human"}
# Table 1 of the paper: success (of 15), travel distance (cm, mean +- std), collisions (of 15).
PAPER_TABLE1 = {
    ("noisy_0.5", "combined"): (14, 53.68, 3.17, 0), ("noisy_0.5", "env"): (12, 53.06, 2.64, 2),
    ("noisy_0.5", "direct"): (14, 59.12, 16.09, 1),
    ("noisy_1.0", "combined"): (14, 59.41, 18.70, 0), ("noisy_1.0", "env"): (12, 53.99, 4.06, 2),
    ("noisy_1.0", "direct"): (14, 71.16, 13.23, 0),
    ("straight", "combined"): (13, 51.63, 1.65, 2), ("straight", "env"): (10, 54.02, 2.38, 9),
    ("straight", "direct"): (11, 49.19, 2.17, 7),
    ("biased", "combined"): (8, 54.60, 11.81, 0), ("biased", "env"): (6, 62.54, 21.46, 1),
    ("biased", "direct"): (3, 65.27, 22.21, 0),
}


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


def make_rollout(arb_env: arbitration.ArbitrationEnv):
    """rollout(actor_params, method, user, key) -> (episode stats, per-step trace); pure."""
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
        return episode_stats(trace, success, dt), trace

    return rollout


@functools.lru_cache(maxsize=8)
def _compiled_rollout(arb_env: arbitration.ArbitrationEnv):
    """The rollouts of an evaluation as one program, one per env so that the calls of an
    evaluation (the sound protocol, then the paper protocol once per method) share its compile
    cache: vmapped over actors (one per method and seed), and for each actor over its rollouts
    (users x episodes), which share its parameters, so the actor runs as matrix products over
    the rollouts rather than one per rollout with per-rollout weights."""
    rollouts = jax.vmap(make_rollout(arb_env), in_axes=(None, None, 0, 0))
    return jax.jit(jax.vmap(rollouts, in_axes=(0, 0, 0, 0)))


_EXECUTABLES: dict[Any, Any] = {}


def _executable(arb_env: arbitration.ArbitrationEnv, args: tuple) -> Any:
    """The evaluation program compiled for these arguments' shapes, once per env and shapes,
    with a line saying so (`arbjax.compilation`)."""
    shapes = jax.tree_util.tree_map(lambda x: (jnp.shape(x), jnp.result_type(x)), args)
    key = (arb_env, str(jax.tree_util.tree_structure(args)), str(shapes))
    if key not in _EXECUTABLES:
        if len(_EXECUTABLES) > 16:
            _EXECUTABLES.clear()
        rollouts = args[2].size
        _EXECUTABLES[key] = compilation.compile_program(
            f"evaluation program ({rollouts} rollouts)", lambda: _compiled_rollout(arb_env).lower(*args))
    return _EXECUTABLES[key]


@dataclasses.dataclass
class Evaluation:
    users: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: int
    episodes: int
    stats: dict[str, np.ndarray]  # each (U, M, S, E)
    trace: dict[str, np.ndarray] | None  # each (U, M, S, E, T, ...) or None


def run_evaluation(arb_env, actor_params, variants, users, methods, seeds, episodes, key, keep_trace=True,
                   seed_index=None):
    """Rolls out users x methods x seeds x episodes in one compiled call.

    Args:
      actor_params: the trained actors stacked over programs (variant-major, seeds inner).
      variants: the run's variant names, the order of `actor_params`.
      seed_index: which trained seeds to evaluate (default all `seeds`).
    """
    args, (m_n, s_n, u_n) = _evaluation_args(arb_env, actor_params, variants, users, methods, seeds, episodes, key,
                                             seed_index)
    stats, trace = _executable(arb_env, args)(*args)

    def arrange(x):  # (M S, U E, ...) -> (U, M, S, E, ...)
        x = np.asarray(x).reshape((m_n, s_n, u_n, episodes) + x.shape[2:])
        return np.moveaxis(x, 2, 0)

    stats = {k: arrange(v) for k, v in stats.items()}
    trace = {k: arrange(v) for k, v in trace.items()} if keep_trace else None
    return Evaluation(tuple(users), tuple(methods), s_n, episodes, stats, trace)


def lower_evaluation(arb_env, actor_params, variants, users, methods, seeds, episodes,
                     platforms: tuple[str, ...] | None = None):
    """`run_evaluation`'s program, lowered (`jax.stages.Lowered`) for `platforms`; `actor_params`
    may be shapes (`jax.ShapeDtypeStruct`)."""
    args, _ = _evaluation_args(arb_env, actor_params, variants, users, methods, seeds, episodes,
                               jax.random.PRNGKey(0), None)
    jitted = _compiled_rollout(arb_env)
    return jitted.lower(*args) if platforms is None else jitted.trace(*args).lower(lowering_platforms=platforms)


def _evaluation_args(arb_env, actor_params, variants, users, methods, seeds, episodes, key, seed_index):
    """The evaluation program's arguments and (methods, seeds, users) counts."""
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
    flat_program = np.asarray(program)[actors[:, 0]] * seeds + seed_index[actors[:, 1]]
    params = jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct((len(flat_program),) + x.shape[1:], x.dtype)
        if isinstance(x, jax.ShapeDtypeStruct) else x[flat_program], actor_params)
    # Common random numbers: the key depends on (user, seed, episode), not on the method.
    fold = jax.vmap(jax.vmap(lambda u, s, e: jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(key, u), s), e),
                             in_axes=(0, None, 0)), in_axes=(None, 0, None))
    keys = fold(jnp.asarray(runs[:, 0]), jnp.asarray(seed_index[actors[:, 1]]), jnp.asarray(runs[:, 1]))
    user_grid = jnp.broadcast_to(jnp.asarray(user_ids[runs[:, 0]]), (len(actors), len(runs)))
    return (params, jnp.asarray(np.asarray(method_ids)[actors[:, 0]]), user_grid, keys), (m_n, s_n, u_n)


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
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[jnp.asarray(pair)], actor_params)
    e = grid[:, 2]
    scene = env_lib.Scene(goal_pos=jnp.asarray(evalset.goal_pos[e]), obstacle_pos=jnp.asarray(evalset.obstacle_pos[e]),
                          obstacle_radius=jnp.asarray(evalset.obstacle_radius[e]),
                          start_pos=jnp.asarray(evalset.start_pos[e]))
    method_ids = jnp.asarray(np.asarray([METHODS.index(m) for m in methods])[grid[:, 0]])
    fn = jax.jit(jax.vmap(make_recorded_rollout(env, policy)))
    stats, trace = fn(params, method_ids, scene, jnp.asarray(evalset.true_goal[e]),
                      jnp.asarray(evalset.human_action[e]), jnp.asarray(evalset.length[e]))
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


# ------------------------------------------------------------------ tables
def t_interval(values: np.ndarray) -> tuple[float, float]:
    """Mean and 95% half-width (Student's t over the given independent values)."""
    from scipy import stats as st  # scipy is a test/eval extra; imported lazily

    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return float("nan"), float("nan")
    if values.size == 1:
        return float(values[0]), float("nan")
    half = st.t.ppf(0.975, values.size - 1) * values.std(ddof=1) / math.sqrt(values.size)
    return float(values.mean()), float(half)


def sound_rows(ev: Evaluation) -> list[dict[str, Any]]:
    rows = []
    for ui, u in enumerate(ev.users):
        for mi, m in enumerate(ev.methods):
            s = {k: v[ui, mi] for k, v in ev.stats.items()}  # (S, E)
            row = {"user": u, "method": m, "seeds": ev.seeds, "episodes_per_seed": ev.episodes}
            for name, key in (("success", "success"), ("travel_cm", "travel_cm"), ("collision", "collision"),
                              ("boundary", "boundary"), ("time_to_goal_s", "time_to_goal_s"),
                              ("decision_fraction", "decision_fraction")):
                if key == "time_to_goal_s":  # over the successful episodes of each seed
                    per_seed = np.array([np.nanmean(r) if np.any(np.isfinite(r)) else np.nan for r in s[key]])
                else:
                    per_seed = s[key].mean(axis=1)
                mean, half = t_interval(per_seed)
                row[name] = mean
                row[name + "_ci95"] = half
                finite = per_seed[np.isfinite(per_seed)]
                row[name + "_sd"] = float(finite.std(ddof=1)) if finite.size > 1 else float("nan")
            rows.append(row)
    return rows


def paper_rows(ev: Evaluation) -> list[dict[str, Any]]:
    """Table 1 layout: counts of `episodes` and travel mean +- std, one model per method."""
    rows = []
    for ui, u in enumerate(ev.users):
        for mi, m in enumerate(ev.methods):
            s = {k: v[ui, mi, 0] for k, v in ev.stats.items()}  # (E,)
            row = {"user": u, "method": m, "episodes": ev.episodes, "success": int(s["success"].sum()),
                   "travel_cm": float(s["travel_cm"].mean()), "travel_cm_std": float(s["travel_cm"].std(ddof=1)),
                   "collision": int(s["collision"].sum()), "boundary": int(s["boundary"].sum())}
            paper = PAPER_TABLE1.get((u, m))
            row["paper_success"], row["paper_travel_cm"], row["paper_travel_cm_std"], row["paper_collision"] = (
                paper if paper else (None, None, None, None))
            rows.append(row)
    return rows


def write_csv(rows: list[dict[str, Any]], path: pathlib.Path) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        for r in rows:
            writer.writerow({k: ("" if v is None else (f"{v:.6g}" if isinstance(v, float) else v))
                             for k, v in r.items()})


def read_csv(path: pathlib.Path) -> list[dict[str, Any]]:
    """Reads a table back: numbers as float/int, empty cells as None."""
    def parse(v):
        if v == "":
            return None
        for cast in (int, float):
            try:
                return cast(v)
            except ValueError:
                pass
        return v

    with open(path, encoding="utf-8") as f:
        return [{k: parse(v) for k, v in r.items()} for r in csv.DictReader(f)]


def _fmt(mean, half, digits=2, pct=False):
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "-"
    scale = 100.0 if pct else 1.0
    text = f"{scale * mean:.{digits}f}"
    if half is not None and not (isinstance(half, float) and math.isnan(half)):
        text += f" ± {scale * half:.{digits}f}"
    return text + ("%" if pct else "")


MIN_SEEDS_FOR_INTERVAL = 5  # fewer seeds: mean +- sd over seeds, not a t-interval


def sound_markdown(rows) -> str:
    """The sound protocol's table: mean over seeds +- the 95% t-interval's half-width, or with
    fewer than `MIN_SEEDS_FOR_INTERVAL` seeds (the cpu preset's 2) +- the sd over seeds, said
    in a line above the table."""
    out = io.StringIO()
    seeds = int(rows[0]["seeds"]) if rows else 0
    spread = "_ci95" if seeds >= MIN_SEEDS_FOR_INTERVAL else "_sd"
    if spread == "_sd":
        out.write(f"Mean ± sd over {seeds} seeds ({int(rows[0]['episodes_per_seed'])} episodes each): too few "
                  f"seeds for an interval (from {MIN_SEEDS_FOR_INTERVAL} up).\n\n")
    out.write("| User | Assistance | Success | Travel (cm) | Collisions | Out of bounds | Time to goal (s) |\n")
    out.write("|---|---|---|---|---|---|---|\n")
    for r in rows:
        def cell(name, digits, pct=False):
            return _fmt(r[name], r.get(name + spread), digits, pct)

        out.write(f"| {USER_LABELS[r['user']]} | {METHOD_LABELS[r['method']]} | {cell('success', 1, True)} | "
                  f"{cell('travel_cm', 1)} | {cell('collision', 1, True)} | {cell('boundary', 1, True)} | "
                  f"{cell('time_to_goal_s', 2)} |\n")
    return out.getvalue()


def paper_markdown(rows) -> str:
    out = io.StringIO()
    out.write("| User | Assistance | Success | Travel (cm) | Collisions | paper: Success | paper: Travel (cm) | paper: Collisions |\n")
    out.write("|---|---|---|---|---|---|---|---|\n")
    for r in rows:
        n = r["episodes"]
        paper = (f"{r['paper_success']}/15 | {r['paper_travel_cm']:.2f} ± {r['paper_travel_cm_std']:.2f} | "
                 f"{r['paper_collision']}/15") if r["paper_success"] is not None else "- | - | -"
        out.write(f"| {USER_LABELS[r['user']]} | {METHOD_LABELS[r['method']]} | {r['success']}/{n} | "
                  f"{r['travel_cm']:.2f} ± {r['travel_cm_std']:.2f} | {r['collision']}/{n} | {paper} |\n")
    return out.getvalue()


# ------------------------------------------------------------------ figures
def plot_authority(ev: Evaluation, path: pathlib.Path, bins: int = 20) -> None:
    """L2 distance of a^S to a^H and to the predicted sub-policy over normalised duration
    (Straight user), for each learned method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    learned = [m for m in ev.methods if m in ("combined", "env")]
    ui = ev.users.index("straight")
    fig, axes = plt.subplots(1, len(learned), figsize=(5 * len(learned), 3.6), squeeze=False)
    for ax, m in zip(axes[0], learned):
        mi = ev.methods.index(m)
        alive = ev.trace["alive"][ui, mi].reshape(-1, ev.trace["alive"].shape[-1])
        for key, label, colour in (("dist_human", "|a^S - a^H|", "tab:blue"),
                                   ("dist_predicted", "|a^S - a^R_pred|", "tab:orange")):
            d = ev.trace[key][ui, mi].reshape(alive.shape)
            sums, counts = np.zeros(bins), np.zeros(bins)
            for row_d, row_a in zip(d, alive):
                n = int(row_a.sum())
                if n == 0:
                    continue
                b = np.minimum((np.arange(n) / n * bins).astype(int), bins - 1)
                np.add.at(sums, b, row_d[:n])
                np.add.at(counts, b, 1)
            x = (np.arange(bins) + 0.5) / bins * 100
            ax.plot(x, sums / np.maximum(counts, 1), color=colour, label=label)
        ax.set_title(f"{METHOD_LABELS[m]}, Straight user")
        ax.set_xlabel("episode duration (%)")
        ax.set_ylabel("L2 distance (normalised actions)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_trajectories(arb_env, ev: Evaluation, path: pathlib.Path, key: jax.Array, user: str = "noisy_0.5") -> None:
    """One scene: Direct and Combined paths, decision points (multimodal FVMM), polar insets.

    `key` is the evaluation's key: the scene drawn is that of its first episode of seed 0.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from arbjax import plotting

    ui = ev.users.index(user)
    key = jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(key, ui), 0), 0)
    state = arb_env.reset_with_user(key, arb_env.user_names.index(user))
    fig = plt.figure(figsize=(9, 7))
    ax = fig.add_axes([0.08, 0.08, 0.6, 0.85])
    scene = state.base.info["scene"]
    # The evaluation's first episode of seed 0 for this user is exactly this scene.
    plotting.draw_scene(ax, arb_env.env.config, scene, int(state.base.info["true_goal"]))
    styles = {"direct": ("0.3", "Direct control"), "combined": ("tab:blue", "Combined reward")}
    inset_points = []
    for m, (colour, label) in styles.items():
        if m not in ev.methods:
            continue
        mi = ev.methods.index(m)
        alive = ev.trace["alive"][ui, mi, 0, 0] > 0
        pos = ev.trace["pos"][ui, mi, 0, 0][alive]
        multi = ev.trace["multimodal"][ui, mi, 0, 0][alive]
        plotting.draw_path(ax, pos, colour, label)
        ax.plot(pos[multi, 1], pos[multi, 0], "o", mfc="none", mec="magenta", ms=6, zorder=7)
        if m == "combined":
            inset_points = [int(i) for i in np.linspace(0, len(pos) - 1, 3).round()]
    ax.plot([], [], "o", mfc="none", mec="magenta", label="decision point (FVMM multimodal)")
    ax.legend(loc="lower left", fontsize=8)
    # Polar insets: the mixture at a few points of the combined run (recomputed from the env).
    if inset_points:
        mi = ev.methods.index("combined")
        pos = ev.trace["pos"][ui, mi, 0, 0]
        angles = np.linspace(-np.pi, np.pi, 256)
        for j, t in enumerate(inset_points):
            s = arb_env.reset_with_user(key, arb_env.user_names.index(user))
            # Recompute sub-policies and scores at that point along the path.
            obs = s.base.obs.replace(gripper_pos=jnp.asarray(pos[t]))
            sub = arb_env.subpolicy.all_goals(obs) / arb_env.max_speed
            ist = intent_lib.init(obs.goal_pos, s.base.obs.gripper_pos, arb_env.intent_config)
            ist = intent_lib.update(ist, obs.gripper_pos, arb_env.intent_config)
            scores = intent_lib.scores(ist, arb_env.intent_config)
            mix = vonmises.from_subpolicies(sub, scores, arb_env.vonmises_config)
            dens = np.exp(np.asarray(jax.vmap(lambda a: vonmises.mixture_log_prob(a, *mix))(jnp.asarray(angles))))
            verdict = bool(vonmises.is_multimodal(mix, arb_env.vonmises_config))
            iax = fig.add_axes([0.72, 0.68 - 0.3 * j, 0.25, 0.25], projection="polar")
            iax.plot(angles, dens, "k--", lw=1)
            for gi in range(sub.shape[0]):
                comp = np.exp(np.asarray(vonmises.log_prob(jnp.asarray(angles), mix.locs[gi], mix.concentrations[gi])))
                iax.plot(angles, float(mix.weights[gi]) * comp, color=plotting.GOAL_COLOURS[gi], lw=1)
            iax.set_xticklabels([])
            iax.set_yticklabels([])
            iax.set_title(f"step {t}: {'multimodal' if verdict else 'unimodal'}\nscores "
                          + "/".join(f"{float(b):.2f}" for b in scores), fontsize=7)
            ax.annotate(str(j + 1), (pos[t, 1], pos[t, 0]), fontsize=9, color="tab:blue", zorder=8,
                        xytext=(4, 4), textcoords="offset points")
            iax.text(0.0, 1.05, str(j + 1), transform=iax.transAxes, fontsize=9, color="tab:blue")
    ax.set_title(f"{USER_LABELS[user]} user: Direct vs Combined; insets: mixture at points 1-3")
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------ CLI
def source_line(checkpoint: pathlib.Path, episodes_done: int, episodes_planned: int) -> str:
    """Which agents an evaluation's tables are of: the checkpoint, and how much of its run it saw."""
    line = f"Agents: checkpoint {checkpoint}, after {episodes_done} of the run's {episodes_planned} training episodes"
    if episodes_done < episodes_planned:
        line += " (warning: the run stopped early; --resume with python -m arbjax.train finishes it)"
    return line + "."


def main(argv: list[str] | None = None) -> int:
    return run_cli(lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    parser = argparse.ArgumentParser(prog="python -m arbjax.evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="run folder written by python -m arbjax.train")
    parser.add_argument("--episodes", type=int, default=None,
                        help="episodes per seed and user for the sound protocol (default: the run's eval_episodes)")
    parser.add_argument("--paper-episodes", type=int, default=15)
    parser.add_argument("--seed", type=int, default=1234)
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
    out = run_dir / "eval"
    check_writable_folder(out, "--run")
    if args.recorded is not None:
        from arbjax.teleop import recording

        if not recording.episode_files(args.recorded):  # before the program is built
            raise UsageError(f"--recorded={args.recorded}: no recorded episodes (episode_*.npz) there")
    try:
        compilation.enable_cache(not args.no_compile_cache)
    except ValueError as err:
        raise UsageError(str(err)) from None
    t0 = time.time()
    try:
        program = Program(config)
    except ValueError as err:  # the run's sub-policy folder
        raise UsageError(f"--run={args.run}: {err}") from None
    state, done, checkpoint = runs.restore_latest(run_dir, program.state_shape())
    source = source_line(checkpoint, done, config.episodes)
    print(source)
    eval_env = program.arbitration_env(arbitration.EVAL_USERS)
    methods = tuple(m for m in METHODS if m in config.variants or m not in LEARNED)
    key = jax.random.PRNGKey(args.seed)
    if args.recorded is not None:
        c = program.env.config
        try:
            evalset = recording.load_evaluation_set(args.recorded, c.episode_length, c.dt, c.max_speed,
                                                    num_goals=c.num_goals, include_aborted=args.include_aborted)
        except ValueError as err:
            raise UsageError(f"--recorded={args.recorded}: {err}") from None
        out.mkdir(exist_ok=True)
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
    out.mkdir(exist_ok=True)

    ev = run_evaluation(eval_env, state.actor_params, config.variants, arbitration.EVAL_USERS, methods,
                        config.seeds, episodes, key)
    rows = sound_rows(ev)
    write_csv(rows, out / "table1_sound.csv")
    write_atomic(out / "table1_sound.md", f"{source}\n\n{sound_markdown(rows)}")
    np.savez_compressed(out / "episodes_sound.npz", **{f"stats_{k}": v for k, v in ev.stats.items()})
    plot_authority(ev, out / "authority.png")
    plot_trajectories(eval_env, ev, out / "trajectories.png", key)

    # Paper protocol: best model per learned method, 15 episodes; baselines use seed 0's scenes.
    best = runs.best_seeds(run_dir, config.variants, config.seeds, upto=done)
    paper_tables = []
    for m in methods:
        seed = best.get(m, 0)
        ev_m = run_evaluation(eval_env, state.actor_params, config.variants, arbitration.EVAL_USERS, (m,),
                              config.seeds, args.paper_episodes, jax.random.fold_in(key, 7), keep_trace=False,
                              seed_index=[seed])
        paper_tables.append(paper_rows(ev_m))
    prow = [r for ui in range(len(arbitration.EVAL_USERS)) for t in paper_tables for r in t[ui:ui + 1]]
    write_csv(prow, out / "table1_paper.csv")
    write_atomic(out / "table1_paper.md", f"{source}\n\n{paper_markdown(prow)}")
    elapsed = time.time() - t0
    write_atomic(out / "summary.json", json.dumps({
        "checkpoint": str(checkpoint), "episodes_trained": done, "episodes_planned": config.episodes,
        "episodes_per_seed": episodes, "paper_episodes": args.paper_episodes,
        "best_seeds": best, "seconds": elapsed, "device": str(jax.devices()[0].device_kind)}, indent=2))
    print(sound_markdown(rows))
    print(source)
    print(f"wrote {out} ({elapsed:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
