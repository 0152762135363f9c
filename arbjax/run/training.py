"""`train(config, run=...) -> Run`: Algorithm 1 for every seed and reward variant of a config.

The library's entry point behind `python -m arbjax.train`. It checks everything first (the
options, the memory the replay buffers and the pretraining need, the sub-policy, the run folder,
the cache folder), then runs the compiled program (`Program.run_chunk`) in chunks of episodes;
after each chunk it appends the metrics, checkpoints once `checkpoint_interval` seconds have
passed since the last and always at the end (`Checkpoints`: a later `resume=True` continues from
any checkpoint exactly) and reports progress, while the next chunk runs. The `Run` it returns
holds the trained actors (`arbjax.run.loading`).
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import time
import types
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from arbjax import compilation, sharding, subpolicy
from arbjax._validate import Fields
from arbjax.errors import (
    UsageError,
    check_overwrite,
    check_writable_folder,
    claim_output_folder,
    move_aside,
    write_atomic,
)
from arbjax.run import exported, memory
from arbjax.run import folder as runs
from arbjax.run.checkpointing import CHECKPOINT_INTERVAL_S, Checkpoints
from arbjax.run.loading import Run, run_from_state
from arbjax.run.program import Program, TrainConfig

WRITER = "arbjax.train"  # the name in a run folder's marker (`arbjax.errors`)

# progress(episodes done, episodes planned, the last chunk's metrics per variant: success, R_env)
Progress = Callable[[int, int, dict[str, dict[str, float]]], None]


def check_run_folder(run_dir: pathlib.Path, config: TrainConfig, resume: bool, overwrite: bool) -> None:
    """Everything about the run folder that can be wrong, before anything in it is touched."""
    if run_dir.exists() and not run_dir.is_dir():
        raise UsageError(f"--run={run_dir}: is a file, not a folder")
    if run_dir.exists() and not (resume or overwrite):
        raise UsageError(f"--run={run_dir}: exists: pass --resume to continue it or --overwrite to start again")
    if resume and not run_dir.exists():
        raise UsageError(f"--resume: {run_dir} does not exist (start it without --resume)")
    if resume and overwrite:
        raise UsageError("--resume and --overwrite: choose one")
    if overwrite:
        check_overwrite(run_dir, WRITER, detail=_unmarked_detail(run_dir), own=runs.RUN_ENTRIES)
    if resume and (run_dir / "checkpoints").exists() and not (run_dir / "checkpoints").is_dir():
        raise UsageError(f"--resume: {run_dir / 'checkpoints'} is a file, not the run's checkpoint folder")
    if resume and run_dir.exists():
        try:
            saved = runs.read_config(run_dir)
        except UsageError as err:
            raise UsageError(f"--resume: {err}; --resume touches nothing there") from None
        # An older folder kept a relative --subpolicy as typed: the same flag, made absolute here, is its own.
        if saved != config and runs.portable(saved) != config:
            diff = saved.differences(config)
            raise UsageError(f"--resume with other options than the run's (saved, given): {diff}")
    check_writable_folder(run_dir.parent if overwrite and run_dir.exists() else run_dir, "--run")


def _unmarked_detail(run_dir: pathlib.Path) -> str:
    """What a folder without the marker holds, for --overwrite's refusal: a run's config.json, or why not."""
    try:
        runs.read_config(run_dir)
    except UsageError as err:
        return f" (and {err})"
    return " (a run of an older arbjax, or copied without it: move or delete it yourself)"


def check(config: TrainConfig, run_dir: pathlib.Path, *, resume: bool, overwrite: bool, devices: int | None,
          stop_after: int | None, checkpoint_interval: float = CHECKPOINT_INTERVAL_S) -> None:
    """Every check `train` makes before it touches a file: a `UsageError` naming the bad option."""
    config.validate()
    if stop_after is not None and (not isinstance(stop_after, int) or isinstance(stop_after, bool)
                                   or stop_after < 1):
        raise UsageError(f"--stop-after={stop_after!r}: must be an integer >= 1 (a checkpoint is written then)")
    Fields(types.SimpleNamespace(checkpoint_interval=checkpoint_interval), "--", error=UsageError).number(
        "checkpoint_interval", low=0, scalar=True)
    try:
        sharding.make_mesh(devices)
    except ValueError as err:  # named by the flag, as every other option is
        raise UsageError(str(err).replace("num_devices=", "--devices=", 1)) from None
    memory.check_training(config, devices)
    try:
        subpolicy.load(config.subpolicy, config.env_config())
    except ValueError as err:
        raise UsageError(f"--subpolicy={config.subpolicy or '(the packaged one)'}: {err}") from None
    check_run_folder(run_dir, config, resume, overwrite)
    if sharding.is_primary() and run_dir.is_dir():  # the first process of a job takes the folder's lock
        runs.check_not_training(run_dir)


def _start_folder(run_dir: pathlib.Path, config: TrainConfig, resume: bool, overwrite: bool):
    """Makes (and marks) the run folder and takes its lock (`folder.RunLock`): (the old run's
    free name, where `overwrite` moved it aside until the new one has its first checkpoint, or
    None; the lock, or None on the job's other processes)."""
    replaced = lock = None
    if overwrite and run_dir.exists() and sharding.is_primary():
        old = runs.RunLock(run_dir)  # no process may start training into it as it moves
        replaced = move_aside(run_dir, ".replaced")
        old.close()
        print(f"--overwrite: the old run is kept in {replaced} until this one's first checkpoint")
    if sharding.is_primary():
        claim_output_folder(run_dir, WRITER, "--run", legacy=runs.is_run_folder)
        lock = runs.RunLock(run_dir)  # before anything in it changes: a second process stops here
        runs.remove_partial_checkpoints(run_dir)
        if not resume:  # a resumed run's config.json is the one it was checked against
            runs.write_config(run_dir, config)
    return replaced, lock


SETUP_LABEL = "set-up program (pretraining, replay buffers)"


def _program_key(program: Program, label: str) -> tuple:
    return (label, repr(program.config), exported.env_key(program.arb_env))


def compiled_program(program: Program, label: str, fn, args: tuple, compiler_options=None):
    """`fn` (a `sharding.sharded_vmap` function of `program`) compiled for `args` (arrays or
    `jax.ShapeDtypeStruct`s), through a kept `jax.export` artifact where one device runs it
    (`arbjax.run.exported`), its PRNG lowered as `fn.prng_kernel` says; returns a function of
    arguments shaped as `args`."""
    jitted, placed = fn.placed(args)
    with compilation.prng_lowering(getattr(fn, "prng_kernel", None)):
        call = exported.compile_exported(label, jitted, tuple(placed), compiler_options=compiler_options,
                                         key=_program_key(program, label))
    return lambda *a: call(*fn.placed(a)[1])


def state_shape(program: Program):
    """The training state's shapes and dtypes: the kept set-up program's outputs where there is
    one (a warm start traces nothing for them), else `Program.state_shape`'s trace."""
    _, placed = program.init.placed((program.keys(), program.variant_ids))
    return program.state_shape(exported.output_shapes(SETUP_LABEL, tuple(placed), _program_key(program, SETUP_LABEL)))


def _initial_state(program: Program, run_dir: pathlib.Path, resume: bool):
    """(state, episodes done): the checkpoint's for a resumed run, else the set-up program's
    (pretraining, empty replay buffers)."""
    found = runs.restore_latest(run_dir, program.state_shape()) if resume else None
    if found:
        state, done, _ = found
        if sharding.is_primary():
            runs.truncate_metrics(run_dir, done)
        print(f"resumed {run_dir} at episode {done}")
        return state, done
    if resume:
        print(f"resumed {run_dir}: it has no checkpoint yet, so it starts again at episode 0")
    keys = program.keys()
    init = compiled_program(program, SETUP_LABEL, program.init, (keys, program.variant_ids))
    if sharding.is_primary():
        (run_dir / "metrics.jsonl").unlink(missing_ok=True)
    return init(keys, program.variant_ids), 0


def check_finite(config: TrainConfig, metrics: dict[str, Any], done: int, actor_params: Any = None) -> None:
    """UsageError naming the learning rates if a chunk's losses, or its last actors
    (`actor_params`, where given), are not finite: the training diverged (its parameters are
    NaN from then on, and its actions, which the environment refuses, leave the arm still).
    Every agent stops with the first. No checkpoint of it is written; the ones before it stay."""
    where = None
    for name in ("critic_loss", "actor_loss"):
        values = np.asarray(metrics.get(name, 0.0)).reshape(len(config.variants) * config.seeds, -1)
        if not np.all(np.isfinite(values)):
            program, episode = np.argwhere(~np.isfinite(values))[0]
            where = int(program), f"{name}={float(values[program, episode])} at episode {done + int(episode) + 1}"
            break
    if where is None and actor_params is not None:
        leaves = [np.asarray(x).reshape(len(config.variants) * config.seeds, -1)
                  for x in jax.tree_util.tree_leaves(jax.device_get(actor_params))]
        bad = np.flatnonzero(~np.all(np.isfinite(np.concatenate(leaves, axis=1)), axis=1))
        if bad.size:
            where = int(bad[0]), f"its actor is not finite after episode {done + config.chunk}"
    if where is not None:
        variant, seed = divmod(where[0], config.seeds)
        raise UsageError(f"--actor-lr={config.ddpg.actor_lr}, --critic-lr={config.ddpg.critic_lr}: the training "
                         f"diverged: {where[1]} ({config.variants[variant]}, seed {seed}); what the run wrote before "
                         "it stays (smaller learning rates or --tau, or rewards of a smaller scale, may train)")


def chunk_summary(config: TrainConfig, metrics: dict[str, Any]) -> dict[str, dict[str, float]]:
    """{variant: {"success": mean success, "return": mean R_env}} over a chunk's episodes and seeds."""
    ok = runs.success_of(metrics).reshape(len(config.variants), config.seeds, -1)
    ret = np.asarray(metrics["episode_return"]).reshape(len(config.variants), config.seeds, -1)
    return {v: {"success": float(ok[i].mean()), "return": float(ret[i].mean())} for i, v in enumerate(config.variants)}


def progress_bar(config: TrainConfig, done: int) -> tuple[Progress, Callable[[], None]]:
    """A tqdm bar as a `Progress`, and the function that closes it."""
    from tqdm import tqdm

    bar = tqdm(total=config.ddpg.num_episodes, initial=done, desc=f"{config.seeds * len(config.variants)} agents",
               unit="ep")
    last = [done]

    def update(episodes: int, planned: int, summary: dict[str, dict[str, float]]) -> None:
        bar.update(episodes - last[0])
        last[0] = episodes
        bar.set_postfix({f"{v}_success": f"{s['success']:.2f}" for v, s in summary.items()}
                        | {f"{v}_Renv": f"{s['return']:.1f}" for v, s in summary.items()})

    return update, bar.close


def check_arguments(config: Any, run: Any, **given: Any) -> None:
    """UsageError naming the argument of `train` that is not of its type (before anything runs)."""
    if not isinstance(config, TrainConfig):
        raise UsageError(f"config={config!r}: must be a TrainConfig (arbjax.PRESETS['cpu'], or TrainConfig(...))")
    if config.subpolicy is not None and not isinstance(config.subpolicy, (str, os.PathLike)):  # read before `check`
        raise UsageError(f"--subpolicy={config.subpolicy!r}: must be a folder's path (a str), or None for the "
                         "packaged sub-policy")
    if run is not None and not isinstance(run, (str, os.PathLike)):
        raise UsageError(f"run={run!r}: must be a folder's path (a str or os.PathLike), or None")
    for name, value in given.items():
        if name in ("resume", "overwrite") and not isinstance(value, bool):
            raise UsageError(f"{name}={value!r}: must be True or False")
        if name == "progress" and not (value is None or isinstance(value, bool) or callable(value)):
            raise UsageError(f"progress={value!r}: must be True, False (or None) or a callable(episodes, planned, "
                             "summary)")
        if name in ("ahead", "meanwhile") and value is not None and not callable(value):
            raise UsageError(f"{name}={value!r}: must be a callable or None")


def train(config: TrainConfig, run: str | os.PathLike | None = None, *, resume: bool = False,
          overwrite: bool = False, progress: bool | Progress = True, devices: int | None = None,
          stop_after: int | None = None, compile_cache: bool = True,
          checkpoint_interval: float = CHECKPOINT_INTERVAL_S,
          ahead: Callable[[Program], Any] | None = None, meanwhile: Callable[[], Any] | None = None) -> Run:
    """Trains `config.seeds` agents per reward variant of `config` into the run folder `run`
    (default `runs/<preset>`) and returns the `Run`.

    Args:
      config: the run's options (`TrainConfig`, e.g. `PRESETS["paper"]`), checked first.
      run: the run folder; it must not exist unless `resume` (continue it from its last
        checkpoint; the options must be the run's) or `overwrite` (start again).
      progress: True draws a progress bar, False nothing, a callable `Progress` gets each
        chunk's summary.
      devices: devices to shard the seeds x variants over (default: all JAX sees).
      stop_after: stop after this many episodes (a checkpoint is written; resume continues).
      checkpoint_interval: seconds of training between two checkpoints (0: after every chunk
        the host keeps up with); the last state is always written. Over several processes
        every chunk's state is written.
      compile_cache: keep compiled programs in the persistent cache (`arbjax.compilation`).
      ahead: called with the training `Program` once it is built, before the set-up runs: to
        begin compiling what follows the training meanwhile (`python -m arbjax.train` begins
        the evaluation's programs, `arbjax.run.evaluation.compile_ahead`).
      meanwhile: called once, right after the first training chunk is dispatched: the caller's
        host work while the devices train (`python -m arbjax.train` begins importing its
        plotting there on an accelerator).

    Raises:
      UsageError: naming the bad option or file, before any file is touched.
    """
    check_arguments(config, run, resume=resume, overwrite=overwrite, progress=progress, ahead=ahead,
                    meanwhile=meanwhile)
    run_dir = pathlib.Path(run if run is not None else f"runs/{config.preset}")
    if run_dir.name in ("", ".", "..") or ".." in run_dir.parts:  # a name to move aside and mark
        run_dir = pathlib.Path(os.path.abspath(run_dir))
    config = runs.portable(config)  # as its config.json reads back, from any folder
    check(config, run_dir, resume=resume, overwrite=overwrite, devices=devices, stop_after=stop_after,
          checkpoint_interval=checkpoint_interval)
    try:
        cache = compilation.enable_cache(compile_cache)
    except ValueError as err:
        raise UsageError(str(err)) from None
    replaced, lock = _start_folder(run_dir, config, resume, overwrite)
    try:
        return _train_in(run_dir, config, replaced, resume=resume, devices=devices, stop_after=stop_after,
                         checkpoint_interval=checkpoint_interval, progress=progress, ahead=ahead,
                         meanwhile=meanwhile, cache=cache)
    finally:
        if lock is not None:
            lock.close()  # the folder's lock, held while the run trained


def _train_in(run_dir: pathlib.Path, config: TrainConfig, replaced: pathlib.Path | None, *, resume: bool,
              devices: int | None, stop_after: int | None, checkpoint_interval: float, progress, ahead, meanwhile,
              cache) -> Run:
    """`train`'s work once the run folder is made, marked and locked."""
    if cache is not None:
        print(f"compilation cache: {cache}")
    t0 = time.time()
    program = Program(config, devices)
    # The training program compiles (on the state's shapes) while the set-up program compiles
    # and runs, and `ahead` may start the programs that follow the training (the evaluation's):
    # at once where the cores allow a third compile beside those two, else once the set-up is
    # compiled, so that the two the training waits for have the cores to themselves.
    chunk_label = f"training program ({config.chunk} episodes a call)"
    pending = compilation.ahead(compiled_program, program, chunk_label, program.run_chunk,
                                (state_shape(program), program.variant_ids), sharding.LOOP_COMPILER_OPTIONS)
    early = compilation.workers() > 1
    if ahead is not None and early:
        ahead(program)
    state, done = _initial_state(program, run_dir, resume)
    if ahead is not None and not early:
        ahead(program)
    stop = config.ddpg.num_episodes if stop_after is None else min(config.ddpg.num_episodes, stop_after)
    print(f"{config.seeds * len(config.variants)} agents on {program.mesh.size} "
          f"{program.mesh.devices.flat[0].platform} device(s)")
    run_chunk = pending.result()
    timings = {"setup_s": time.time() - t0}
    report, close = progress_bar(config, done) if progress is True else (progress or None, None)
    t_train = time.time()
    # Each chunk is dispatched before the last one's metrics are written, and the checkpoints
    # are written by `Checkpoints`' worker thread, so the devices train while the host writes (no
    # buffer is donated: a checkpoint reads a state a running chunk started from).
    checkpoints = Checkpoints(run_dir, interval=checkpoint_interval)
    try:
        pending = run_chunk(state, program.variant_ids) if done < stop else None
        if meanwhile is not None and pending is not None:
            meanwhile()
        while pending is not None:
            state, metrics = pending
            pending = run_chunk(state, program.variant_ids) if done + config.chunk < stop else None
            metrics = sharding.unshard(metrics)
            if sharding.is_primary():
                runs.append_metrics(run_dir, config, metrics, done)
            try:  # a diverged state is never checkpointed
                check_finite(config, metrics, done, state.actor_params if jax.process_count() == 1 else None)
            except UsageError:
                checkpoints.close()  # the write begun before it ends first
                raise
            done += config.chunk
            checkpoints.offer(state, done, last=pending is None)
            if replaced is not None and checkpoints.written and sharding.is_primary():
                shutil.rmtree(replaced)  # the old run this command moved aside, and nothing else
                replaced = None
            if report is not None:
                report(done, config.ddpg.num_episodes, chunk_summary(config, metrics))
        checkpoints.close()
    except BaseException:
        if close is not None:
            close()  # the bar's line ends before the error's
        checkpoints.end()  # a write in flight ends before the process can
        raise
    if replaced is not None and checkpoints.written and sharding.is_primary():
        shutil.rmtree(replaced)
    if close is not None:
        close()
    timings["train_s"] = time.time() - t_train
    if sharding.is_primary():
        timings["env_steps"] = sum(r["episode_length"] for r in runs.read_metrics(run_dir))
        if resume:  # the seconds of every segment of the run that reached its end, the last one's added
            timings = runs.add_timings(runs.read_timings(run_dir), timings)
        write_atomic(run_dir / "timings.json", json.dumps(timings, indent=2))
    latest = runs.latest_checkpoint(run_dir)
    checkpoint = latest[0] if latest else None
    return run_from_state(run_dir, config, sharding.unshard(state.actor_params), done, checkpoint, program)
