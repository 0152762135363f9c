"""`python -m arbjax.evaluate --run DIR`: Table 1 and Fig. 3 of the paper for a trained run.

The command line of `arbjax.run.evaluation.evaluate` (also `arbjax.evaluate(run, ...)`): it
loads the run (`arbjax.load_run`), evaluates it and writes the tables and figures.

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
import pathlib
import sys
import time
import types
from collections.abc import Callable
from typing import Any

import numpy as np

from arbjax import cli, compilation
from arbjax.errors import (
    UsageError,
    check_output_folder,
    claim_output_folder,
    run_cli,
    write_atomic,
)
from arbjax.report.tables import sound_markdown, sound_rows, write_csv
from arbjax.run import evaluation, loading, memory
from arbjax.run import folder as runs
from arbjax.run.evaluation import Tables, source_line
from arbjax.run.program import Program

# The rollouts' API, re-exported for the benchmarks and tests that call it through this module.
from arbjax.run.recorded import make_recorded_rollout, recorded_episode_rows, run_recorded_evaluation  # noqa: F401
from arbjax.run.rollouts import (  # noqa: F401
    episode_keys,
    episode_stats,
    figure_of,
    lower_protocols,
    make_rollout,
    protocol_keys,
    run_evaluation,
    score_entropy,
    start_protocols,
    subpolicy_spread,
)

evaluate = evaluation.evaluate

OUTPUT_FILES = evaluation.OUTPUT_FILES
WRITER = "arbjax.evaluate"  # the name in the marker of an --out folder


def parser() -> argparse.ArgumentParser:
    """The command line's flags."""
    parser = cli.ArgumentParser(prog="python -m arbjax.evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="run folder written by python -m arbjax.train")
    parser.add_argument("--episodes", type=int, default=None,
                        help="episodes per seed and user for the sound protocol (default: the run's eval_episodes)")
    parser.add_argument("--paper-episodes", type=int, default=evaluation.PAPER_EPISODES)
    parser.add_argument("--seed", type=int, default=evaluation.HELD_OUT_SEED,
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
    return parser


def check_output(run_dir: pathlib.Path, out: str | None = None) -> tuple[pathlib.Path, str]:
    """The evaluation's output folder (`out`, default RUN/eval) and the flag that names it,
    checked before any work: new, empty, or the evaluation's own (`arbjax.errors`)."""
    path = pathlib.Path(run_dir) / "eval" if out is None else pathlib.Path(out)
    flag = "--run" if out is None else "--out"
    check_output_folder(path, flag, OUTPUT_FILES, WRITER)
    return path, flag


def main(argv: list[str] | None = None, program: Program | None = None,
         meanwhile: Callable[[], Any] | None = None, trained: loading.Run | None = None) -> int:
    """The command line; `program`: the run's `Program` when the caller has built it (the main
    job, `arbjax.train`), so that nothing of it is built twice; `meanwhile`: the caller's host
    work, done while the device rolls out (`arbjax.run.evaluation.evaluate`); `trained`: the
    `Run` the caller has just trained into `--run` (`arbjax.train`'s, its actors in memory),
    evaluated as it is where its checkpoint is the folder's newest, instead of reading that
    checkpoint back."""
    return run_cli(lambda: _main(argv, program, meanwhile, trained))


def _recorded(run: loading.Run, args: argparse.Namespace, out: pathlib.Path, out_flag: str, t0: float) -> int:
    """`--recorded`: the recorded episodes replayed under every method and seed."""
    from arbjax.teleop import recording

    task = evaluation.task_of(run)
    c = task.env.config
    try:
        evalset = recording.load_evaluation_set(args.recorded, c.episode_length, c.dt, c.max_speed,
                                                num_goals=c.num_goals, include_aborted=args.include_aborted)
    except ValueError as err:
        raise UsageError(f"--recorded={args.recorded}: {err}") from None
    claim_output_folder(out, WRITER, out_flag, OUTPUT_FILES)
    ev = run_recorded_evaluation(task, run.actor_params, run.config.variants, run.config.seeds,
                                 run.methods, evalset)
    rows = sound_rows(ev)
    source = source_line(run.checkpoint, run.episodes, run.config.ddpg.num_episodes)
    write_csv(rows, out / "recorded_sound.csv")
    write_atomic(out / "recorded_sound.md", f"{source}\n\n{sound_markdown(rows)}")
    write_csv(recorded_episode_rows(ev, evalset), out / "recorded_episodes.csv")
    np.savez_compressed(out / "recorded_episodes.npz", files=np.asarray(evalset.files),
                        methods=np.asarray(ev.methods), **{f"stats_{k}": v for k, v in ev.stats.items()},
                        **{f"trace_{k}": v for k, v in ev.trace.items()})
    print(sound_markdown(rows))
    print(f"{len(evalset.files)} recorded episodes x {run.config.seeds} seeds; wrote {out} ({time.time() - t0:.1f} s)")
    return 0


def _main(argv: list[str] | None, program: Program | None = None, meanwhile: Callable[[], Any] | None = None,
          trained: loading.Run | None = None) -> int:
    args = parser().parse_args(argv)
    run_dir = pathlib.Path(args.run)
    try:
        config = runs.read_config(run_dir)
    except UsageError as err:
        raise UsageError(f"--run={args.run}: {err}") from None
    episodes = config.eval_episodes if args.episodes is None else args.episodes
    evaluation.check_episodes(episodes, args.paper_episodes)
    evaluation.check_seed(args.seed)
    if args.include_aborted and args.recorded is None:
        raise UsageError("--include-aborted: is for --recorded (the simulated users abandon no episode)")
    found = runs.checkpoints(run_dir)
    if not found:
        raise UsageError(f"--run={args.run}: no finished checkpoint in {run_dir / 'checkpoints'}")
    out, out_flag = check_output(run_dir, args.out)
    if args.recorded is not None:
        from arbjax.teleop import recording

        if not recording.episode_files(args.recorded):  # before the run is loaded
            raise UsageError(f"--recorded={args.recorded}: {recording.no_episodes(args.recorded)}")
    try:
        compilation.enable_cache(not args.no_compile_cache)
    except ValueError as err:
        raise UsageError(str(err)) from None
    t0 = time.time()
    if _is_newest(trained, run_dir, config, found):
        run = trained
    else:
        try:
            run = loading.load_run(run_dir)
        except UsageError as err:
            raise UsageError(f"--run={args.run}: {err}") from None
    if args.recorded is None:  # once the run is read: its seeds are its checkpoint's
        memory.check_evaluation(config, episodes, args.paper_episodes)
    if program is not None:
        run = loading.Run(run.path, run.config, run.actor_params, run.episodes, run.checkpoint, program)
    print(source_line(run.checkpoint, run.episodes, config.ddpg.num_episodes))
    if args.recorded is not None:
        return _recorded(run, args, out, out_flag, t0)
    claim_output_folder(out, WRITER, out_flag, OUTPUT_FILES)
    tables: Tables = evaluate(run, episodes, args.seed, args.paper_episodes, meanwhile=meanwhile)
    tables.write(out, out_flag)
    print(tables.sound_markdown())
    print(tables.source)
    print(f"wrote {out} ({time.time() - t0:.1f} s)")
    return 0


def _is_newest(trained: loading.Run | None, run_dir: pathlib.Path, config, found) -> bool:
    """Whether `trained` is the run in `run_dir` as its newest finished checkpoint holds it."""
    if trained is None or trained.checkpoint is None or trained.config != config:
        return False
    newest, episodes = found[-1]
    return (pathlib.Path(trained.path).resolve() == run_dir.resolve() and trained.episodes == episodes
            and pathlib.Path(trained.checkpoint).resolve() == pathlib.Path(newest).resolve())


class _Callable(types.ModuleType):
    """`arbjax.evaluate(run, ...)` is `arbjax.run.evaluation.evaluate`, and `arbjax.evaluate`
    stays the module that `python -m arbjax.evaluate` runs: the module is callable."""

    def __call__(self, *args: Any, **kwargs: Any) -> Tables:
        return evaluation.evaluate(*args, **kwargs)


sys.modules[__name__].__class__ = _Callable

if __name__ == "__main__":
    raise SystemExit(main())
