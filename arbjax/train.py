"""`python -m arbjax.train`: train arbitration agents for many seeds and both reward variants.

A thin Python shell around one compiled program (`arbitration.make_trainer`, vmapped over
seeds x reward variants): it runs the program in chunks of episodes, draws a progress bar with
the success rate and return, writes per-episode metrics (`metrics.jsonl`, one line per
episode, seed and variant), saves orbax checkpoints between chunks and resumes exactly from
them, plots the training curves, and finally runs the evaluation (`arbjax.evaluate`).

Presets: `cpu` (default; 2 CPU cores, a few minutes) and `paper` (12 seeds, both variants,
200 episodes, for a GPU).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import shutil
import time
from typing import Any

import jax
import numpy as np

from arbjax import compilation, evaluate, sharding, subpolicy
from arbjax.errors import UsageError, check_writable_folder, run_cli, write_atomic
from arbjax.run import exported
from arbjax.run.folder import (
    append_metrics,
    read_config,
    read_metrics,
    restore_latest,
    save_checkpoint,
    success_of,
    truncate_metrics,
    write_config,
)
from arbjax.run.program import DDPG_FLAGS, PRESETS, Program, TrainConfig
from arbjax.task import arbitration, methods

# Bytes of replay buffer per stored transition and agent (s_t, s_t+1, a, r, flags, the cached
# head features, the episode extras), for the paper's networks; tests/test_train.py pins it
# against the program's state shapes.
REPLAY_BYTES_PER_TRANSITION = 400


def lower_main_job(program: Program, platforms: tuple[str, ...] | None = None) -> dict[str, Any]:
    """The main job's programs lowered on shapes alone, nothing run: "set-up" (pretraining and
    replay buffers), "training chunk" and "evaluation" (the sound protocol's), each a
    `jax.stages.Lowered` for `platforms` (default: the devices')."""
    config = program.config
    state = program.state_shape()
    eval_env = program.arbitration_env(arbitration.EVAL_USERS)
    evaluated = tuple(m for m in methods.METHODS if m in config.variants or m not in methods.LEARNED)
    return {
        "set-up": program.init.lower(program.keys(), program.variant_ids, platforms=platforms),
        "training chunk": program.run_chunk.lower(state, program.variant_ids, platforms=platforms),
        "evaluation": evaluate.lower_evaluation(eval_env, state.actor_params, config.variants,
                                                arbitration.EVAL_USERS, evaluated, config.seeds,
                                                config.eval_episodes, platforms=platforms,
                                                figure=evaluate.figure_of(evaluated)),
    }

def compiled_program(program: Program, label: str, fn, args: tuple, compiler_options=None):
    """`fn` (a `sharding.sharded_vmap` function of `program`) compiled for `args`, through a kept
    `jax.export` artifact where one device runs it (`arbjax.run.exported`); returns a function of
    arguments shaped as `args`."""
    jitted, placed = fn.placed(args)
    call = exported.compile_exported(label, jitted, tuple(placed), compiler_options=compiler_options,
                                     key=(label, repr(program.config), exported.env_key(program.arb_env)))
    return lambda *a: call(*fn.placed(a)[1])


# ------------------------------------------------------------------ plots
def plot_curves(run_dir: pathlib.Path, window: int = 10) -> pathlib.Path:
    """Fig. 3, first two panels: success rate and R_env per episode, mean over seeds with a
    band (one standard error), moving average of `window` episodes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(run_dir)
    config = read_config(run_dir)
    window = max(1, min(window, max(r["episode"] for r in rows)))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for variant, colour in zip(config.variants, ("tab:blue", "tab:orange")):
        label = {"combined": "combined reward (R_agree + R_env)", "env": "environment reward (R_env)"}[variant]
        for ax, key, title in ((axes[0], "env/goal_reached", "success rate"),
                               (axes[1], "episode_return", "R_env per episode")):
            data = np.full((config.seeds, max(r["episode"] for r in rows)), np.nan)
            for r in rows:
                if r["variant"] == variant:
                    data[r["seed"], r["episode"] - 1] = r[key]
            kernel = np.ones(window) / window
            smooth = np.stack([np.convolve(np.nan_to_num(d), kernel, mode="valid") for d in data])
            x = np.arange(window, data.shape[1] + 1)
            mean = smooth.mean(0)
            err = smooth.std(0, ddof=1) / np.sqrt(smooth.shape[0]) if smooth.shape[0] > 1 else 0 * mean
            ax.plot(x, mean, color=colour, label=label)
            ax.fill_between(x, mean - err, mean + err, color=colour, alpha=0.25)
            ax.set_title(title)
            ax.set_xlabel("training episode")
    axes[0].set_ylim(-0.02, 1.02)
    axes[0].legend(loc="lower right", fontsize=8)
    fig.suptitle(f"training curves, {config.seeds} seeds, moving average {window} (band: 1 s.e.)", fontsize=9)
    fig.tight_layout()
    out = run_dir / "training_curves.png"
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def write_curves_csv(run_dir: pathlib.Path) -> pathlib.Path:
    rows = read_metrics(run_dir)
    config = read_config(run_dir)
    out = run_dir / "training_curves.csv"
    with open(out, "w", encoding="utf-8") as f:
        f.write("episode,variant,success_mean,return_mean,seeds\n")
        for variant in config.variants:
            for e in sorted({r["episode"] for r in rows}):
                sel = [r for r in rows if r["variant"] == variant and r["episode"] == e]
                f.write(f"{e},{variant},{np.mean([r['env/goal_reached'] for r in sel]):.4f},"
                        f"{np.mean([r['episode_return'] for r in sel]):.4f},{len(sel)}\n")
    return out


# ------------------------------------------------------------------ CLI
def parse_args(argv: list[str] | None) -> tuple[TrainConfig, argparse.Namespace]:
    parser = argparse.ArgumentParser(
        prog="python -m arbjax.train", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--preset", default="cpu", choices=tuple(PRESETS),
                        help="starting point for every other option: cpu (2 cores, minutes) or paper (GPU)")
    parser.add_argument("--run", default=None, help="run folder (default: runs/<preset>)")
    parser.add_argument("--resume", action="store_true", help="continue the run folder from its last checkpoint")
    parser.add_argument("--overwrite", action="store_true", help="delete an existing run folder first")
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
    cpu, paper = PRESETS["cpu"], PRESETS["paper"]
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        if f.name in ("preset", "ddpg"):
            continue
        if f.name == "variants":
            parser.add_argument(flag, default=None, help="comma-separated: combined,env")
        elif f.name == "train_users":
            parser.add_argument(flag, default=None,
                                help="comma-separated simulated users to train with, one drawn per episode "
                                     f"(default: {','.join(f.default)}; evaluation covers every user)")
        elif f.name == "subpolicy":
            parser.add_argument(flag, default=None, help="sub-policy checkpoint folder (default: the packaged one)")
        else:
            parser.add_argument(flag, type=type(f.default), default=None,
                                help=f"(preset value: cpu {getattr(cpu, f.name)}, paper {getattr(paper, f.name)})")
    for name, flag in DDPG_FLAGS.items():
        parser.add_argument(flag, dest="ddpg." + name, metavar=flag[2:].upper().replace("-", "_"),
                            type=type(getattr(cpu.ddpg, name)), default=None,
                            help=f"DDPG (preset value: cpu {getattr(cpu.ddpg, name)}, paper {getattr(paper.ddpg, name)})")
    args = parser.parse_args(argv)
    config = PRESETS[args.preset]
    changes = {}
    for f in dataclasses.fields(TrainConfig):
        v = getattr(args, f.name, None)
        if f.name not in ("preset", "ddpg") and v is not None:
            changes[f.name] = tuple(x for x in v.split(",") if x) if f.name in ("variants", "train_users") else v
    ddpg_changes = {name: getattr(args, "ddpg." + name) for name in DDPG_FLAGS
                    if getattr(args, "ddpg." + name) is not None}
    if ddpg_changes:
        changes["ddpg"] = config.ddpg.replace(**ddpg_changes)
    return config.replace(**changes), args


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


def check_memory(config: TrainConfig) -> None:
    """UsageError naming --buffer-size if the replay buffers cannot fit: past int32 indices, or
    (on a CPU) past this machine's memory."""
    if config.ddpg.buffer_size > 2**31 - 1:
        raise UsageError(f"--buffer-size={config.ddpg.buffer_size}: must be < 2**31 (the buffer's int32 indices)")
    agents = config.seeds * len(config.variants)
    need = config.ddpg.buffer_size * agents * REPLAY_BYTES_PER_TRANSITION
    try:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return
    if jax.default_backend() == "cpu" and need > 0.8 * have:
        raise UsageError(f"--buffer-size={config.ddpg.buffer_size}: the replay buffers need about {need / 2**30:.1f} GiB "
                         f"({config.ddpg.buffer_size} transitions x {agents} agents x ~{REPLAY_BYTES_PER_TRANSITION} B), "
                         f"more than this machine's {have / 2**30:.1f} GiB allows")


def check_run_folder(run_dir: pathlib.Path, config: TrainConfig, args: argparse.Namespace) -> None:
    """Everything about the run folder that can be wrong, before anything in it is touched."""
    if run_dir.exists() and not run_dir.is_dir():
        raise UsageError(f"--run={run_dir}: is a file, not a folder")
    if run_dir.exists() and not (args.resume or args.overwrite):
        raise UsageError(f"--run={run_dir}: exists: pass --resume to continue it or --overwrite to start again")
    if args.resume and not run_dir.exists():
        raise UsageError(f"--resume: {run_dir} does not exist (start it without --resume)")
    if args.resume and args.overwrite:
        raise UsageError("--resume and --overwrite: choose one")
    if (args.resume or args.overwrite) and run_dir.exists():
        try:
            saved = read_config(run_dir)
        except UsageError as err:
            flag = "--resume" if args.resume else "--overwrite"
            raise UsageError(f"{flag}: {err}; {flag} touches nothing there") from None
        if args.resume and saved != config:
            diff = saved.differences(config)
            raise UsageError(f"--resume with other options than the run's (saved, given): {diff}")
    check_writable_folder(run_dir.parent if args.overwrite and run_dir.exists() else run_dir, "--run")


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
    sharding.initialize_distributed_from_env()
    # Everything is checked before the run folder is touched: the options, the memory the replay
    # buffers need, the sub-policy the program will load, the run folder, the cache folder.
    config.validate()
    try:
        sharding.make_mesh(args.devices)
    except ValueError as err:
        raise UsageError(str(err)) from None
    check_memory(config)
    try:
        subpolicy.load(config.subpolicy, config.env_config())
    except ValueError as err:
        raise UsageError(f"--subpolicy={config.subpolicy or '(the packaged one)'}: {err}") from None
    run_dir = pathlib.Path(args.run or f"runs/{config.preset}")
    check_run_folder(run_dir, config, args)
    try:
        cache = compilation.enable_cache(not args.no_compile_cache)
    except ValueError as err:
        raise UsageError(str(err)) from None
    # --overwrite keeps the old run aside until the new one has its first checkpoint.
    replaced = run_dir.with_name(run_dir.name + ".replaced")
    if args.overwrite and run_dir.exists() and sharding.is_primary():
        if replaced.exists():  # an earlier --overwrite that did not get that far: the old run is there
            shutil.rmtree(run_dir)
        else:
            run_dir.rename(replaced)
        print(f"--overwrite: the old run is kept in {replaced} until this one's first checkpoint")
    if sharding.is_primary():
        run_dir.mkdir(parents=True, exist_ok=True)
        if not args.resume:  # a resumed run's config.json is the one it was checked against
            write_config(run_dir, config)

    from tqdm import tqdm

    if cache is not None:
        print(f"compilation cache: {cache}")
    t0 = time.time()
    program = Program(config, args.devices)
    found = restore_latest(run_dir, program.state_shape()) if args.resume else None
    keys = program.keys()
    if found:
        state, done, _ = found
        if sharding.is_primary():
            truncate_metrics(run_dir, done)
        print(f"resumed {run_dir} at episode {done}")
    else:
        init = compiled_program(program, "set-up program (pretraining, replay buffers)", program.init,
                                (keys, program.variant_ids))
        state = init(keys, program.variant_ids)
        done = 0
        if sharding.is_primary():
            (run_dir / "metrics.jsonl").unlink(missing_ok=True)
    stop = config.ddpg.num_episodes if args.stop_after is None else min(config.ddpg.num_episodes, args.stop_after)
    programs = config.seeds * len(config.variants)
    print(f"{programs} agents on {program.mesh.size} {program.mesh.devices.flat[0].platform} device(s)")
    run_chunk = compiled_program(program, f"training program ({config.chunk} episodes a call)", program.run_chunk,
                                 (state, program.variant_ids), sharding.LOOP_COMPILER_OPTIONS)
    timings = {"setup_s": time.time() - t0}
    bar = tqdm(total=config.ddpg.num_episodes, initial=done, desc=f"{programs} agents", unit="ep")
    t_train = time.time()
    while done < stop:
        state, metrics = run_chunk(state, program.variant_ids)
        metrics = sharding.unshard(metrics)
        if sharding.is_primary():
            append_metrics(run_dir, config, metrics, done)
        done += config.chunk
        save_checkpoint(run_dir, state, done)
        if replaced.exists() and sharding.is_primary():
            shutil.rmtree(replaced)
        ok = success_of(metrics).reshape(len(config.variants), config.seeds, -1)
        ret = np.asarray(metrics["episode_return"]).reshape(len(config.variants), config.seeds, -1)
        bar.update(config.chunk)
        bar.set_postfix({f"{v}_success": f"{ok[i].mean():.2f}" for i, v in enumerate(config.variants)}
                        | {f"{v}_Renv": f"{ret[i].mean():.1f}" for i, v in enumerate(config.variants)})
    bar.close()
    timings["train_s"] = time.time() - t_train
    if not sharding.is_primary():  # the first process writes files, plots and evaluates
        return 0
    steps = sum(r["episode_length"] for r in read_metrics(run_dir))
    timings["env_steps"] = steps
    write_atomic(run_dir / "timings.json", json.dumps(timings, indent=2))
    if done < config.ddpg.num_episodes:
        print(f"stopped at episode {done} of {config.ddpg.num_episodes}; --resume continues from the checkpoint")
        return 0
    curves = plot_curves(run_dir)
    write_curves_csv(run_dir)
    print(f"wrote {curves}")
    if not args.no_eval:
        return evaluate.main(["--run", str(run_dir)] + (["--no-compile-cache"] if args.no_compile_cache else []),
                             program=program)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
