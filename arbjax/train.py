"""`python -m arbjax.train`: train arbitration agents for many seeds and both reward variants.

The command line of `arbjax.train` (`arbjax.run.training.train`): it parses the flags into a
`TrainConfig`, trains (a progress bar with the success rate and return, per-episode metrics in
`metrics.jsonl`, orbax checkpoints every `--checkpoint-interval` seconds and at the end, which
`--resume` continues from exactly), plots the training curves, and finally runs the evaluation
(`arbjax.evaluate`).

Presets: `cpu` (default; 2 CPU cores, a few minutes) and `paper` (12 seeds, both variants,
200 episodes, for a GPU).
"""

from __future__ import annotations

import argparse
import importlib
import os
import pathlib
import sys
import threading
import types
from typing import Any

import jax

from arbjax import cli, evaluate, sharding
from arbjax.errors import UsageError, run_cli
from arbjax.report import curves
from arbjax.run import evaluation, memory, options, training
from arbjax.run.loading import run_methods
from arbjax.run.program import PRESETS, Program, TrainConfig
from arbjax.task import arbitration


def lower_main_job(program: Program, platforms: tuple[str, ...] | None = None) -> dict[str, Any]:
    """The main job's programs lowered on shapes alone, nothing run: "set-up" (pretraining and
    replay buffers), "training chunk" and "evaluation" (both protocols' rollouts), each a
    `jax.stages.Lowered` for `platforms` (default: the devices')."""
    config = program.config
    state = program.state_shape()
    eval_env = program.arbitration_env(arbitration.EVAL_USERS)
    evaluated = run_methods(config)
    return {
        "set-up": program.init.lower(program.keys(), program.variant_ids, platforms=platforms),
        "training chunk": program.run_chunk.lower(state, program.variant_ids, platforms=platforms),
        "evaluation": evaluate.lower_protocols(eval_env, state.actor_params, config.variants,
                                               arbitration.EVAL_USERS, evaluated, config.seeds,
                                               config.eval_episodes, evaluation.PAPER_EPISODES,
                                               platforms=platforms, figure=evaluate.figure_of(evaluated)),
    }

# ------------------------------------------------------------------ CLI
def parser() -> argparse.ArgumentParser:
    """The command line's flags: its own, then every run option's (`arbjax.run.options`)."""
    parser = cli.ArgumentParser(
        prog="python -m arbjax.train", description=__doc__.split("\n\n")[0],
        formatter_class=options.DefaultsHelp)
    parser.add_argument("--preset", default=TrainConfig().preset, choices=tuple(PRESETS),
                        help="starting point for every other option: cpu (2 cores, minutes) or paper (GPU)")
    parser.add_argument("--run", default=None, help="run folder (default: runs/<preset>)")
    parser.add_argument("--resume", action="store_true", help="continue the run folder from its last checkpoint")
    parser.add_argument("--overwrite", action="store_true",
                        help="start a run folder this command wrote again (the old run goes once the new one has "
                             "its first checkpoint; refused while the folder holds anything else, such as "
                             "RUN/teleop's recordings or a file of yours)")
    parser.add_argument("--no-eval", action="store_true", help="skip the evaluation at the end")
    parser.add_argument("--devices", type=int, default=None,
                        help="devices to shard the seeds x variants over (default: all JAX sees)")
    parser.add_argument("--cpu-devices", type=int, default=None,
                        help="on a CPU, split it into this many JAX devices (at most one per core) for --devices "
                             "to shard the agents over: faster on several cores, but the numbers then differ from "
                             "a 1-device run in the last bits, and RL amplifies that. 0: one per core. Default: "
                             "JAX's (one device, or the count XLA_FLAGS forces). No effect on a GPU's devices")
    parser.add_argument("--no-compile-cache", action="store_true",
                        help="do not keep compiled programs in the persistent cache (default: "
                             "$ARBJAX_CACHE_DIR, else ~/.cache/arbjax/jax; the next run then loads them)")
    parser.add_argument("--stop-after", type=int, default=None,
                        help="stop after this many episodes (a checkpoint is written; --resume continues)")
    parser.add_argument("--checkpoint-interval", type=float, default=training.CHECKPOINT_INTERVAL_S,
                        help="seconds of training between two checkpoints, which --resume continues from (a kill "
                             "loses about this much, plus a chunk and a write); 0: after every chunk. The run's "
                             "last state is always written; over several processes, every chunk's")
    options.add_flags(parser)
    return parser


def parse_args(argv: list[str] | None) -> tuple[TrainConfig, argparse.Namespace]:
    args = parser().parse_args(argv)
    return options.config_from_flags(args, PRESETS[args.preset]), args


def cpu_device_count(requested: int | None) -> int:
    """The CPU devices to make: 1 for None (bitwise the same results on any machine), `requested`,
    or for 0 the cores this process may use."""
    if requested is None:
        return 1
    if not isinstance(requested, int) or isinstance(requested, bool) or requested < 0:
        raise ValueError(f"--cpu-devices={requested!r}: must be an integer >= 0")
    if requested == 0:
        return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return requested


def set_cpu_devices(count: int, explicit: bool) -> None:
    """Asks JAX for `count` CPU devices; once a backend runs (e.g. `main` called in a process that
    already used JAX) that is only possible if it already has them, or if nobody asked (default)."""
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:
        have = len(jax.devices("cpu"))
        if explicit and have != count:
            raise ValueError(f"--cpu-devices={count}: JAX already started with {have} CPU devices in this "
                             "process; pass it before any JAX work (e.g. from the command line)") from None


def main(argv: list[str] | None = None) -> int:
    return run_cli(lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    try:
        config, args = parse_args(argv)
        # Before anything starts a JAX backend, so that --devices can shard the agents over one CPU
        # device per core (XLA runs a small program's matrix products on one core at a time).
        if args.cpu_devices is not None:  # else JAX's own default (one, or XLA_FLAGS' forced count)
            set_cpu_devices(cpu_device_count(args.cpu_devices), explicit=True)
    except ValueError as err:
        raise UsageError(str(err)) from None
    if args.resume and not args.no_eval:  # the evaluation's folder, before any training (a new run's is new)
        evaluate.check_output(pathlib.Path(args.run or f"runs/{config.preset}"))
    if not args.no_eval:  # the evaluation that follows the training is checked before it
        memory.check_evaluation(config.validate(), config.eval_episodes, evaluation.PAPER_EPISODES, "--eval-episodes",
                                paper_flag=None)
    try:
        sharding.initialize_distributed_from_env()
    except ValueError as err:  # a bad ARBJAX_* variable, named
        raise UsageError(str(err)) from None
    # The evaluation's programs compile while the training's compile and run (unless the run
    # stops early, or only on the first of several processes, which evaluates).
    ahead = None if args.no_eval or args.stop_after is not None or not sharding.is_primary() else evaluation.compile_ahead
    run = training.train(config, args.run, resume=args.resume, overwrite=args.overwrite, devices=args.devices,
                         stop_after=args.stop_after, checkpoint_interval=args.checkpoint_interval,
                         compile_cache=not args.no_compile_cache, ahead=ahead,
                         meanwhile=None if ahead is None else prefetch_plotting)
    if not sharding.is_primary():  # the first process writes files, plots and evaluates
        return 0
    if run.episodes < config.ddpg.num_episodes:
        print(f"stopped at episode {run.episodes} of {config.ddpg.num_episodes}; --resume continues from the checkpoint")
        return 0
    plotted = []

    def plot() -> None:
        plotted.append(True)  # once, even if it fails
        print(f"wrote {curves.plot_curves(run.path)}")
        curves.write_curves_csv(run.path)

    if args.no_eval:
        plot()
        return 0
    # The curves are drawn while the device rolls the evaluation out (or after an evaluation that
    # stopped before it began).
    try:
        return evaluate.main(["--run", str(run.path)] + (["--no-compile-cache"] if args.no_compile_cache else []),
                             program=run.program, meanwhile=plot, trained=run)
    finally:
        if not plotted:
            plot()


def prefetch_plotting() -> threading.Thread | None:
    """Imports matplotlib and the scene drawing (`arbjax.report.plotting`, about 0.8 s) in a
    worker thread where the training runs on an accelerator: the main job calls it once the first
    training chunk is dispatched (`training.train(meanwhile=)`), while its host waits on the
    devices, so that the curves and the evaluation's figures find them imported. On the CPU the
    training takes the cores that an import would, and the curves are drawn while the
    evaluation runs, so nothing is begun there. The thread imports only: what fails is raised
    by the drawing's own import."""
    if jax.default_backend() == "cpu":
        return None

    def load() -> None:
        try:
            importlib.import_module("arbjax.report.plotting")
        except Exception:  # noqa: BLE001 - the drawing's own import says what is wrong
            pass

    thread = threading.Thread(target=load, name="arbjax-plotting-import", daemon=True)
    thread.start()
    return thread


train = training.train


class _Callable(types.ModuleType):
    """`arbjax.train(config, ...)` is `arbjax.run.training.train`, and `arbjax.train` stays the
    module that `python -m arbjax.train` runs: the module is callable."""

    def __call__(self, *args: Any, **kwargs: Any) -> training.Run:
        return training.train(*args, **kwargs)


sys.modules[__name__].__class__ = _Callable

if __name__ == "__main__":
    raise SystemExit(main())
