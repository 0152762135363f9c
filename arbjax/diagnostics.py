"""`python -m arbjax.diagnostics`: why a run (or a task) is good or bad, without writing code.

For every simulated user and assistance method it rolls out held-out episodes and reports
success, the share of episodes that ended at a wrong object, collisions, and over five phases
of the episode (0-20%, ..., 80-100% of its duration):

- the fraction of steps at decision points (the FVMM multimodal, `arbjax.vonmises`);
- the goal scores' entropy, divided by log G (1: uniform scores, 0: certain);
- the spread of the sub-policies' directions: the largest angle (degrees) between two goals'
  sub-policy actions;
- the authority: the L2 distance of a^S to a^H and to the predicted (highest-score)
  sub-policy, as in Fig. 3's last two panels.

`--run DIR` diagnoses a trained run (the learned methods beside Direct control and Linear
blending). Without `--run` it diagnoses the task alone, for the scene, sub-policy, intent and
user set given by the options (Direct control and Linear blending, which need no training),
so the effect of a task change can be seen in seconds. It writes `diagnostics.json`,
`diagnostics.md` and `diagnostics.png` to `--out` (default: `<run>/diagnostics`).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time
from typing import Any

import jax
import numpy as np

from arbjax import cli, compilation, evaluate, subpolicy
from arbjax import env as env_lib
from arbjax.errors import (
    UsageError,
    check_output_folder,
    claim_output_folder,
    only_files,
    remove_stale_temps,
    run_cli,
    write_atomic,
)
from arbjax.report import tables
from arbjax.run import folder as runs
from arbjax.run import loading, memory, options
from arbjax.run.program import MAX_COUNT, TrainConfig, make_task
from arbjax.task import arbitration, methods

PHASES = 5


def phase_means(values: np.ndarray, alive: np.ndarray, phases: int = PHASES) -> np.ndarray:
    """Mean of `values` (..., T) over the alive steps of each phase of each episode's duration,
    then over episodes: (..., E, T) -> (..., phases). A phase no episode reaches is NaN."""
    steps = alive.sum(-1, keepdims=True)
    t = np.arange(values.shape[-1])
    phase = np.minimum((t / np.maximum(steps, 1) * phases).astype(int), phases - 1)
    out = []
    for k in range(phases):
        w = alive * (phase == k)
        total = w.sum((-2, -1))
        out.append(np.where(total > 0, (values * w).sum((-2, -1)) / np.maximum(total, 1), np.nan))
    return np.stack(out, -1)


def summarise(ev: tables.Evaluation) -> dict[str, Any]:
    """The diagnostics of an evaluation with traces: per user and method, overall and by phase."""
    tr = ev.trace
    alive = tr["alive"]
    series = {
        "decision_fraction": tr["multimodal"].astype(np.float64),
        "score_entropy": tr["score_entropy"],
        "spread_deg": tr["spread_deg"],
        "dist_to_human": tr["dist_human"],
        "dist_to_predicted": tr["dist_predicted"],
    }
    out: dict[str, Any] = {"users": list(ev.users), "methods": list(ev.methods), "seeds": ev.seeds,
                           "episodes": ev.episodes, "phases": PHASES, "rows": []}
    for ui, user in enumerate(ev.users):
        for mi, method in enumerate(ev.methods):
            a = alive[ui, mi].reshape(-1, alive.shape[-1])
            st = {k: ev.stats[k][ui, mi] for k in ("success", "collision", "steps", "boundary")}
            # An episode that ended early without success or leaving the table grasped another object.
            ended = st["steps"] < alive.shape[-1]
            row = {"user": user, "method": method,
                   "success": float(st["success"].mean()),
                   "collision": float(st["collision"].mean()),
                   "wrong_object": float(((st["success"] == 0) & ended & (st["boundary"] == 0)).mean())}
            for name, v in series.items():
                v = v[ui, mi].reshape(a.shape)
                row[name] = float((v * a).sum() / max(a.sum(), 1))
                row[f"{name}_by_phase"] = [float(x) for x in phase_means(v, a)]
            out["rows"].append(row)
    return out


def markdown(summary: dict[str, Any]) -> str:
    head = ("| User | Method | Success | Wrong object | Collisions | Decision points | by phase (5 x 20%) | Score entropy "
            "| by phase | Spread (deg) | a^S to a^H | a^S to predicted |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in summary["rows"]:
        fmt = lambda xs, pct=False: " ".join("-" if np.isnan(x) else (f"{100 * x:.0f}" if pct else f"{x:.2f}")  # noqa: E731
                                             for x in xs)
        lines.append(
            f"| {tables.USER_LABELS[r['user']]} | {methods.METHOD_LABELS[r['method']]} | {100 * r['success']:.1f}% "
            f"| {100 * r.get('wrong_object', np.nan):.1f}% | {100 * r['collision']:.1f}% | {100 * r['decision_fraction']:.1f}% "
            f"| {fmt(r['decision_fraction_by_phase'], True)} | {r['score_entropy']:.2f} "
            f"| {fmt(r['score_entropy_by_phase'])} | {r['spread_deg']:.0f} | {r['dist_to_human']:.2f} "
            f"| {r['dist_to_predicted']:.2f} |")
    return head + "\n".join(lines) + "\n"


def plot(summary: dict[str, Any], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = (np.arange(PHASES) + 0.5) / PHASES * 100
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    panels = (("decision_fraction_by_phase", "decision points (fraction of steps)"),
              ("score_entropy_by_phase", "score entropy / log G"),
              ("spread_deg_by_phase", "sub-policy spread (deg)"),
              (None, "authority: |a^S - a^H| (solid), |a^S - a^R_pred| (dashed)"))
    for ax, (key, title) in zip(axes, panels):
        for r in summary["rows"]:
            label = f"{r['user']} / {r['method']}"
            if key is None:
                line, = ax.plot(x, r["dist_to_human_by_phase"], label=label)
                ax.plot(x, r["dist_to_predicted_by_phase"], "--", color=line.get_color())
            else:
                ax.plot(x, r[key], label=label)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("episode duration (%)")
    axes[0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


TABLE1_USERS = ("noisy_0.5", "noisy_1.0", "straight", "biased")


def _decision_fraction(run: pathlib.Path, eval_dir: str = "eval") -> list[float]:
    """The combined reward's decision-point share per Table 1 user, from `eval/episodes_sound.npz`
    (axes: `arbitration.EVAL_USERS`, the evaluated methods in `methods.METHODS` order, seeds,
    episodes)."""
    config = runs.read_config(run)
    evaluated = list(loading.run_methods(config))
    stats = np.load(run / eval_dir / "episodes_sound.npz")["stats_decision_fraction"]
    m = evaluated.index("combined")
    return [float(stats[arbitration.EVAL_USERS.index(u), m].mean()) for u in TABLE1_USERS]


def compare(run_dirs: list[pathlib.Path], eval_dir: str = "eval") -> str:
    """One markdown row per evaluated run (its `<eval_dir>/table1_sound.csv`): the combined reward's
    success and collisions per Table 1 user (mean over seeds, 95% interval), its decision-point
    share, and Direct control's and Linear blending's success over the same users.

    Raises ValueError naming a run without an evaluation or without the combined reward.
    """
    head = ("| run | " + " | ".join(f"{tables.USER_LABELS[u]}: success / collisions" for u in TABLE1_USERS)
            + " | decision points | Direct control success | Linear blending success |\n"
            + "|---" * (len(TABLE1_USERS) + 4) + "|\n")
    lines = []
    for run in run_dirs:
        path = run / eval_dir / "table1_sound.csv"
        if not path.exists():
            raise ValueError(f"{path}: missing (evaluate the run first: python -m arbjax.evaluate --run {run})")
        rows = {(r["user"], r["method"]): r for r in tables.read_csv(path)}
        if not any(m == "combined" for _, m in rows):
            raise ValueError(f"{path}: no combined-reward rows")
        cells = [f"{100 * rows[(u, 'combined')]['success']:.1f} ± {100 * rows[(u, 'combined')]['success_ci95']:.1f}% / "
                 f"{100 * rows[(u, 'combined')]['collision']:.1f}%" for u in TABLE1_USERS]
        frac = [rows[(u, "combined")].get("decision_fraction") for u in TABLE1_USERS]
        if any(f is None or f == "" for f in frac):  # an evaluation from before the column: its episodes
            frac = _decision_fraction(run, eval_dir)
        frac = f"{100 * np.mean(frac):.1f}%"
        base = [f"{100 * np.mean([rows[(u, m)]['success'] for u in TABLE1_USERS]):.1f}%" for m in ("direct", "blend")]
        lines.append(f"| {run.name} | " + " | ".join(cells) + f" | {frac} | {base[0]} | {base[1]} |")
    return head + "\n".join(lines) + "\n"


# An --out folder of an arbjax older than the output markers holds only these (`arbjax.errors`).
OUTPUT_FILES = only_files(runs.DIAGNOSTICS_FILES)
WRITER = "arbjax.diagnostics"  # the name in the marker of an --out folder (`arbjax.errors`)


def main(argv: list[str] | None = None) -> int:
    return run_cli(lambda: _main(argv))


def parser() -> argparse.ArgumentParser:
    """The command line's flags."""
    parser = cli.ArgumentParser(prog="python -m arbjax.diagnostics", description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", default=None, help="a run folder of python -m arbjax.train (default: the task alone)")
    parser.add_argument("--out", default=None, help="output folder (default: <run>/diagnostics, or runs/diagnostics)")
    parser.add_argument("--episodes", type=int, default=50, help="episodes per user (and seed, for a run)")
    parser.add_argument("--seed", type=int, default=4321, help="PRNG seed of the diagnosed episodes")
    parser.add_argument("--users", default=",".join(arbitration.EVAL_USERS), help="comma-separated users")
    options.add_flags(parser, options.TASK_OPTIONS, ddpg=False)  # without --run: the task's options
    parser.add_argument("--compare", nargs="+", default=None, metavar="RUN",
                        help="print one table row per evaluated run folder (the combined reward by Table 1 user) "
                             "and exit; nothing is rolled out")
    parser.add_argument("--eval-dir", default=None,
                        help="with --compare: the evaluation folder inside each run (e.g. one of python -m "
                             "arbjax.evaluate --seed S --out RUN/NAME)")
    return parser


def _load_run(path: str) -> loading.Run:
    """The run of --run, its errors naming the flag as the other commands' do."""
    try:
        return loading.load_run(path)
    except UsageError as err:
        raise UsageError(f"--run={path}: {err}") from None


def _main(argv: list[str] | None) -> int:
    args = parser().parse_args(argv)
    if args.compare is not None:
        try:
            print(compare([pathlib.Path(r) for r in args.compare], "eval" if args.eval_dir is None else args.eval_dir), end="")
        except ValueError as err:
            raise UsageError(f"--compare: {err}") from None
        return 0
    if args.eval_dir is not None:
        raise UsageError(f"--eval-dir={args.eval_dir}: is for --compare (the evaluation folder in each run compared)")
    if args.run is not None and not pathlib.Path(args.run).is_dir():  # before the folder inside it
        raise UsageError(f"--run={args.run}: " + ("is a file, not a run folder" if pathlib.Path(args.run).exists()
                                                  else "no such run folder"))
    # The output folder is checked before the rollouts, not after.
    out = pathlib.Path(args.out or (pathlib.Path(args.run) / "diagnostics" if args.run else "runs/diagnostics"))
    check_output_folder(out, "--run" if args.run and not args.out else "--out", OUTPUT_FILES, WRITER)
    try:
        if not 1 <= args.episodes <= MAX_COUNT:
            raise ValueError(f"--episodes={args.episodes}: must be an integer in [1, {MAX_COUNT}]")
        evaluate.evaluation.check_seed(args.seed)
        user_names = tuple(u for u in args.users.split(",") if u)
        bad = [u for u in user_names if u not in arbitration.EVAL_USERS]
        if bad or not user_names:
            raise ValueError(f"--users={args.users}: choose from {arbitration.EVAL_USERS}")
        if len(set(user_names)) < len(user_names):
            raise ValueError(f"--users={args.users}: names a user twice")
        given = [options.flag_of(f) for f in args.run_options if getattr(args, f) is not None]
        if args.run is not None and given:  # a run is diagnosed with its own config.json's options
            raise ValueError(f"{given[0]}: a task option is for the task alone; --run={args.run} is "
                             "diagnosed with its own options (drop one or the other)")
        if args.run is not None:
            run = _load_run(args.run)
            config = run.config
            eval_env = run.task(arbitration.EVAL_USERS)
        else:
            config = options.config_from_flags(args, TrainConfig()).replace(seeds=1, variants=("combined",)).validate()
            env = env_lib.BaxterReach(config.env_config())
            try:
                policy = subpolicy.load(config.subpolicy, env.config)
            except ValueError as err:
                raise UsageError(f"--subpolicy={config.subpolicy}: {err}") from None
            eval_env = make_task(config, env, policy, arbitration.EVAL_USERS)
        methods, seeds = (len(run.methods), config.seeds) if args.run is not None else (2, 1)
        memory.check_rollouts(len(user_names) * methods * seeds * args.episodes, config.ddpg.episode_length,
                              "--episodes", args.episodes)
    except ValueError as err:
        raise UsageError(str(err)) from None
    remove_stale_temps(out)  # what a killed run left half-written, before the rollouts
    compilation.enable_cache()
    t0 = time.time()
    if args.run is not None:
        actor_params, evaluated = run.actor_params, run.methods
        seeds, variants = config.seeds, config.variants
    else:  # the task alone: no actor is read (Direct control and blending); zeros of its shapes
        shapes = loading.actor_shapes(config, eval_env)
        actor_params = jax.device_put(jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), shapes))
        evaluated, seeds, variants = ("direct", "blend"), 1, ("combined",)
    ev = evaluate.run_evaluation(eval_env, actor_params, variants, user_names, evaluated, seeds, args.episodes,
                                 evaluate.protocol_keys(args.seed)[0])
    summary = summarise(ev)
    summary["task"] = {"scene": config.scene, "episode_end": config.episode_end, "intent_beta": config.intent_beta,
                       "intent_evidence": config.intent_evidence, "intent_cost": config.intent_cost,
                       "decision_test": config.decision_test, "peak_threshold": config.peak_threshold,
                       "wrong_object_reward": config.wrong_object_reward, "user_set": config.user_set,
                       "subpolicy": str(config.subpolicy or "packaged")}
    claim_output_folder(out, WRITER, "--out", OUTPUT_FILES)
    write_atomic(out / "diagnostics.json", json.dumps(summary, indent=2))
    table = markdown(summary)
    write_atomic(out / "diagnostics.md", table)
    plot(summary, out / "diagnostics.png")
    print(table)
    print(f"wrote {out} ({time.time() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
