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
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from arbjax import arbitration, compilation, ddpg, sharding, subpolicy
from arbjax import env as env_lib
from arbjax import intent as intent_lib

RUN_VERSION = 2
# A version-1 run folder predates the task fields: it ran the "tall" scene, ending only at the
# true goal, with beta 250 / m read off the executed path and the legacy users (its sub-policy folder, if any, is kept).
_V1_TASK = {"scene": "tall", "episode_end": "true_goal", "intent_beta": 250.0, "intent_evidence": "path",
            "user_set": "legacy"}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything a run depends on (written to `config.json` of the run)."""

    preset: str = "cpu"
    seeds: int = 2
    variants: tuple[str, ...] = arbitration.VARIANTS
    episodes: int = 100
    chunk: int = 10  # episodes per compiled call (progress, metrics and checkpoints between)
    warmup_episodes: int = 5
    actor_delay_episodes: int = 10  # after the warm-up, only the critic learns for these episodes
    batch_size: int = 64
    buffer_size: int = 20_000
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    gamma: float = 0.95
    tau: float = 0.005
    exploration_noise: float = 0.1
    unroll: int = 1
    pretrain_episodes: int = 16
    pretrain_steps: int = 800
    eval_episodes: int = 20
    seed: int = 0
    subpolicy: str | None = None  # checkpoint directory; None: the one shipped for the scene
    # The task (docs/results.md's ablation turns these back one at a time):
    scene: str = "paper"  # arbjax.env.SCENES: "paper", or "tall" (the earlier 50 cm obstacle)
    episode_end: str = "any_object"  # arbjax.env.EPISODE_ENDS: "any_object", or "true_goal" (earlier)
    intent_beta: float = intent_lib.IntentConfig().beta  # Dragan-Srinivasa temperature (1/m)
    intent_evidence: str = "user"  # arbjax.intent.EVIDENCE: the user's commands, or "path" (earlier)
    user_set: str = "paper"  # arbitration.USER_SETS: "paper", or "legacy" (Biased offset any way)
    # Beyond the paper: "scores", the actor's layers after the frozen head also read the goal scores.
    actor_input: str = "paper"

    def replace(self, **kw: Any) -> TrainConfig:
        return dataclasses.replace(self, **kw)

    def validate(self) -> TrainConfig:
        if not isinstance(self.actor_delay_episodes, int) or self.actor_delay_episodes < 0:
            raise ValueError(f"--actor-delay-episodes={self.actor_delay_episodes!r}: must be an integer >= 0")
        for name in ("seeds", "episodes", "chunk", "warmup_episodes", "batch_size", "buffer_size",
                     "unroll", "pretrain_episodes", "pretrain_steps", "eval_episodes"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"--{name.replace('_', '-')}={v!r}: must be an integer >= 1")
        if self.warmup_episodes > self.episodes:
            raise ValueError(f"--warmup-episodes={self.warmup_episodes}: must be <= --episodes={self.episodes}")
        if self.episodes % self.chunk:
            raise ValueError(f"--chunk={self.chunk}: must divide --episodes={self.episodes}")
        if not self.variants or any(v not in arbitration.VARIANTS for v in self.variants):
            raise ValueError(f"--variants={','.join(self.variants)}: choose from {arbitration.VARIANTS}")
        if self.scene not in env_lib.SCENES:
            raise ValueError(f"--scene={self.scene!r}: choose from {tuple(env_lib.SCENES)}")
        if self.episode_end not in env_lib.EPISODE_ENDS:
            raise ValueError(f"--episode-end={self.episode_end!r}: choose from {env_lib.EPISODE_ENDS}")
        if self.actor_input not in arbitration.ACTOR_INPUTS:
            raise ValueError(f"--actor-input={self.actor_input!r}: choose from {arbitration.ACTOR_INPUTS}")
        if self.user_set not in arbitration.USER_SETS:
            raise ValueError(f"--user-set={self.user_set!r}: choose from {arbitration.USER_SETS}")
        if self.intent_evidence not in intent_lib.EVIDENCE:
            raise ValueError(f"--intent-evidence={self.intent_evidence!r}: choose from {intent_lib.EVIDENCE}")
        if not (isinstance(self.intent_beta, (int, float)) and np.isfinite(self.intent_beta)
                and self.intent_beta >= 0):
            raise ValueError(f"--intent-beta={self.intent_beta!r}: must be a finite number >= 0")
        if self.preset not in PRESETS:
            raise ValueError(f"--preset={self.preset!r}: choose from {tuple(PRESETS)}")
        self.ddpg_config(env_lib.scene_config(self.scene).episode_length).validate()
        return self

    def ddpg_config(self, episode_length: int) -> ddpg.DDPGConfig:
        return arbitration.default_ddpg_config(episode_length).replace(
            num_episodes=self.episodes, warmup_episodes=self.warmup_episodes,
            actor_delay_episodes=self.actor_delay_episodes, batch_size=self.batch_size,
            buffer_size=self.buffer_size, actor_lr=self.actor_lr, critic_lr=self.critic_lr,
            gamma=self.gamma, tau=self.tau, exploration_noise=self.exploration_noise, unroll=self.unroll)

    def pretrain_config(self) -> arbitration.PretrainConfig:
        return arbitration.PretrainConfig(episodes=self.pretrain_episodes, head_steps=self.pretrain_steps,
                                          actor_steps=self.pretrain_steps)


PRESETS = {
    "cpu": TrainConfig(),
    "paper": TrainConfig(preset="paper", seeds=12, episodes=200, chunk=20, batch_size=128,
                         buffer_size=50_000, pretrain_episodes=64, pretrain_steps=2000, eval_episodes=100),
}


class Program:
    """The compiled training program for one run config (built once, called per chunk)."""

    def __init__(self, config: TrainConfig, devices: int | None = None):
        self.config = config
        self.env = env_lib.BaxterReach(env_lib.scene_config(config.scene, config.episode_end))
        self.policy = subpolicy.load(config.subpolicy, self.env.config)
        self.arb_env = self.arbitration_env(arbitration.TRAIN_USERS)
        self.ddpg_config = config.ddpg_config(self.env.config.episode_length)
        self.trainer = arbitration.make_trainer(self.arb_env, self.ddpg_config, config.pretrain_config())
        variants = jnp.asarray([arbitration.VARIANTS.index(v) for v in config.variants], jnp.int32)
        # Programs: variant-major, seeds inner; the same seed keys for both variants so the
        # variants differ only in their reward.
        self.variant_ids = jnp.repeat(variants, config.seeds)
        self.seed_ids = jnp.tile(jnp.arange(config.seeds), len(config.variants))
        # Programs are sharded over a one-axis device mesh (padded to a multiple of the device
        # count); on one device this is plain jit(vmap).
        self.mesh = sharding.make_mesh(devices)
        self.init = sharding.sharded_vmap(self.trainer.init, self.mesh)
        chunk = config.chunk
        self.run_chunk = sharding.sharded_vmap(lambda s, v: self.trainer.run_episodes(s, v, chunk), self.mesh,
                                               compiler_options=sharding.LOOP_COMPILER_OPTIONS)

    def arbitration_env(self, user_names: tuple[str, ...]) -> arbitration.ArbitrationEnv:
        """The run's task (scene, sub-policy, intent, user set) with these users."""
        c = self.env.config
        return arbitration.ArbitrationEnv(
            self.env, self.policy, user_names=user_names, user_set=self.config.user_set,
            actor_input=self.config.actor_input,
            intent_config=intent_lib.IntentConfig(evidence=self.config.intent_evidence, beta=float(self.config.intent_beta),
                                                  max_speed=c.max_speed, dt=c.dt))

    def lowered(self, platforms: tuple[str, ...] | None = None) -> dict[str, Any]:
        """The main job's programs lowered on shapes alone, nothing run: "set-up" (pretraining
        and replay buffers), "training chunk" and "evaluation" (the sound protocol's), each a
        `jax.stages.Lowered` for `platforms` (default: the devices')."""
        from arbjax import evaluate

        state = self.state_shape()
        eval_env = self.arbitration_env(arbitration.EVAL_USERS)
        methods = tuple(m for m in evaluate.METHODS if m in self.config.variants or m in ("direct", "blend"))
        return {
            "set-up": self.init.lower(self.keys(), self.variant_ids, platforms=platforms),
            "training chunk": self.run_chunk.lower(state, self.variant_ids, platforms=platforms),
            "evaluation": evaluate.lower_evaluation(eval_env, state.actor_params, self.config.variants,
                                                    arbitration.EVAL_USERS, methods, self.config.seeds,
                                                    self.config.eval_episodes, platforms=platforms),
        }

    def keys(self) -> jax.Array:
        base = jax.random.PRNGKey(self.config.seed)
        return jax.vmap(lambda i: jax.random.fold_in(base, i))(self.seed_ids)

    def initial_state(self):
        return self.init(self.keys(), self.variant_ids)

    def state_shape(self):
        return jax.eval_shape(self.init, self.keys(), self.variant_ids)


# ------------------------------------------------------------------ run folder
def _config_to_json(config: TrainConfig) -> dict[str, Any]:
    return {"version": RUN_VERSION, **dataclasses.asdict(config)}


def _config_from_json(data: dict[str, Any]) -> TrainConfig:
    data = dict(data)
    version = data.pop("version", None)
    # Folders written while the GPU kernels existed name them; "off" was the only CPU setting.
    for gone in ("fused_update", "fused_step"):
        value = data.pop(gone, "off")
        if value != "off":
            raise ValueError(f"run config {gone}={value!r}: the Pallas kernels are gone from arbjax; "
                             "this run cannot be continued here")
    if version == 1:
        data = {**_V1_TASK, **data}
    elif version != RUN_VERSION:
        raise ValueError(f"run config version {version!r}, expected {RUN_VERSION}")
    data["variants"] = tuple(data["variants"])
    return TrainConfig(**data)


def save_checkpoint(run_dir: pathlib.Path, state, episodes_done: int) -> pathlib.Path:
    """Writes `checkpoints/<episodes>` atomically (temp folder, then rename); impure."""
    import orbax.checkpoint as ocp

    root = run_dir / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    final = (root / f"{episodes_done:06d}").resolve()
    tmp = final.with_name(final.name + ".partial")
    # Every process takes part in the orbax save; only the first touches the folders.
    if sharding.is_primary() and tmp.exists():
        shutil.rmtree(tmp)
    sharding.barrier("checkpoint-start")
    ocp.PyTreeCheckpointer().save(tmp, sharding.unshard(state))
    if sharding.is_primary():
        (tmp / "DONE").write_text(json.dumps({"episodes": episodes_done}))
        if final.exists():
            shutil.rmtree(final)
        tmp.rename(final)
    sharding.barrier("checkpoint-done")
    return final


def latest_checkpoint(run_dir: pathlib.Path) -> tuple[pathlib.Path, int] | None:
    root = run_dir / "checkpoints"
    if not root.exists():
        return None
    done = sorted(p for p in root.iterdir() if p.is_dir() and (p / "DONE").exists() and p.name.isdigit())
    if not done:
        return None
    return done[-1], int(done[-1].name)


def load_checkpoint(path: pathlib.Path, shape_tree):
    """Restores a training state and checks it against the program's state structure."""
    import orbax.checkpoint as ocp

    target = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), shape_tree)
    try:
        state = ocp.PyTreeCheckpointer().restore(path.resolve(), item=target)
    except Exception as err:  # orbax raises many types for damaged or foreign files
        raise ValueError(f"{path}: not a checkpoint of this run's program ({err})") from err
    bad = [str(p) for p, a, b in zip(jax.tree_util.tree_leaves_with_path(state),
                                     jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(target))
           if np.shape(a) != np.shape(b)]
    if bad:
        raise ValueError(f"{path}: shapes differ from this run's program at {bad[:3]}")
    return jax.tree_util.tree_map(jnp.asarray, state)


def is_run_folder(path: pathlib.Path) -> bool:
    """Whether `path` holds a run of `python -m arbjax.train` (a `config.json` that reads as one)."""
    try:
        _config_from_json(json.loads((path / "config.json").read_text()))
    except (OSError, ValueError, TypeError, KeyError):
        return False
    return True


def append_metrics(run_dir: pathlib.Path, config: TrainConfig, metrics: dict[str, np.ndarray], start: int) -> None:
    """One JSON line per (episode, seed, variant); metrics arrays are (programs, chunk)."""
    names = sorted(metrics)
    programs, chunk = np.asarray(metrics[names[0]]).shape[:2]
    variants = np.repeat(np.arange(len(config.variants)), config.seeds)
    seeds = np.tile(np.arange(config.seeds), len(config.variants))
    with open(run_dir / "metrics.jsonl", "a", encoding="utf-8") as f:
        for e in range(chunk):
            for p in range(programs):
                row = {"episode": start + e + 1, "seed": int(seeds[p]), "variant": config.variants[variants[p]]}
                row.update({k: float(np.asarray(metrics[k])[p, e]) for k in names})
                f.write(json.dumps(row) + "\n")


def read_metrics(run_dir: pathlib.Path) -> list[dict[str, Any]]:
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def truncate_metrics(run_dir: pathlib.Path, episodes: int) -> None:
    """Keeps only rows up to `episodes` (what the checkpoint being resumed had seen)."""
    rows = [r for r in read_metrics(run_dir) if r["episode"] <= episodes]
    path = run_dir / "metrics.jsonl"
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    tmp.replace(path)


def success_of(metrics: dict[str, np.ndarray]) -> np.ndarray:
    return np.asarray(metrics["env/goal_reached"]) > 0


# ------------------------------------------------------------------ plots
def plot_curves(run_dir: pathlib.Path, window: int = 10) -> pathlib.Path:
    """Fig. 3, first two panels: success rate and R_env per episode, mean over seeds with a
    band (one standard error), moving average of `window` episodes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(run_dir)
    config = _config_from_json(json.loads((run_dir / "config.json").read_text()))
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
    config = _config_from_json(json.loads((run_dir / "config.json").read_text()))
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
    for f in dataclasses.fields(TrainConfig):
        if f.name == "preset":
            continue
        flag = "--" + f.name.replace("_", "-")
        if f.name == "variants":
            parser.add_argument(flag, default=None, help="comma-separated: combined,env")
        elif f.name == "subpolicy":
            parser.add_argument(flag, default=None, help="sub-policy checkpoint folder (default: the packaged one)")
        else:
            parser.add_argument(flag, type=type(f.default), default=None,
                                help=f"(preset value: cpu {getattr(PRESETS['cpu'], f.name)}, "
                                     f"paper {getattr(PRESETS['paper'], f.name)})")
    args = parser.parse_args(argv)
    config = PRESETS[args.preset]
    changes = {}
    for f in dataclasses.fields(TrainConfig):
        v = getattr(args, f.name, None)
        if f.name != "preset" and v is not None:
            changes[f.name] = tuple(x for x in v.split(",") if x) if f.name == "variants" else v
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


def main(argv: list[str] | None = None) -> int:
    try:
        config, args = parse_args(argv)
        # Before anything starts a JAX backend, so that --devices can shard the agents over one CPU
        # device per core (XLA runs a small program's matrix products on one core at a time).
        if args.cpu_devices is not None:  # else JAX's own default (one, or XLA_FLAGS' forced count)
            set_cpu_devices(cpu_device_count(args.cpu_devices), explicit=True)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    sharding.initialize_distributed_from_env()
    try:
        config.validate()
        sharding.make_mesh(args.devices)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    run_dir = pathlib.Path(args.run or f"runs/{config.preset}")
    # Everything is checked before the run folder is touched: the options above, the folder, the
    # sub-policy the program will load.
    try:
        subpolicy.load(config.subpolicy, env_lib.scene_config(config.scene, config.episode_end))
    except ValueError as err:
        print(f"error: --subpolicy: {err}", file=sys.stderr)
        return 2
    if run_dir.exists() and not (args.resume or args.overwrite):
        print(f"error: {run_dir} exists: pass --resume to continue it or --overwrite to start again",
              file=sys.stderr)
        return 2
    if (args.resume or args.overwrite) and run_dir.exists() and not is_run_folder(run_dir):
        print(f"error: --run={run_dir}: not a run folder of arbjax (no readable config.json of a run); "
              f"{'--resume' if args.resume else '--overwrite'} touches nothing there", file=sys.stderr)
        return 2
    if args.resume and not run_dir.exists():
        print(f"error: --resume: {run_dir} does not exist (start it without --resume)", file=sys.stderr)
        return 2
    if args.resume:
        saved = _config_from_json(json.loads((run_dir / "config.json").read_text()))
        if saved != config:
            diff = {k: (getattr(saved, k), getattr(config, k)) for k in dataclasses.asdict(config)
                    if getattr(saved, k) != getattr(config, k)}
            print(f"error: --resume with other options than the run's (saved, given): {diff}", file=sys.stderr)
            return 2
    # --overwrite keeps the old run aside until the new one has its first checkpoint.
    replaced = run_dir.with_name(run_dir.name + ".replaced")
    if args.overwrite and run_dir.exists() and not args.resume and sharding.is_primary():
        if replaced.exists():  # an earlier --overwrite that did not get that far: the old run is there
            shutil.rmtree(run_dir)
        else:
            run_dir.rename(replaced)
        print(f"--overwrite: the old run is kept in {replaced} until this one's first checkpoint")
    if sharding.is_primary():
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(_config_to_json(config), indent=2))

    from tqdm import tqdm

    try:
        cache = compilation.enable_cache(not args.no_compile_cache)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if cache is not None:
        print(f"compilation cache: {cache}")
    t0 = time.time()
    program = Program(config, args.devices)
    found = latest_checkpoint(run_dir) if args.resume else None
    keys = program.keys()
    if found:
        state = load_checkpoint(found[0], program.state_shape())
        done = found[1]
        if sharding.is_primary():
            truncate_metrics(run_dir, done)
        print(f"resumed {run_dir} at episode {done}")
    else:
        init = program.init.bind(compilation.compile_program(
            "set-up program (pretraining, replay buffers)", lambda: program.init.lower(keys, program.variant_ids)))
        state = init(keys, program.variant_ids)
        done = 0
        if sharding.is_primary():
            (run_dir / "metrics.jsonl").unlink(missing_ok=True)
    stop = config.episodes if args.stop_after is None else min(config.episodes, args.stop_after)
    programs = config.seeds * len(config.variants)
    print(f"{programs} agents on {program.mesh.size} {program.mesh.devices.flat[0].platform} device(s)")
    run_chunk = program.run_chunk.bind(compilation.compile_program(
        f"training program ({config.chunk} episodes a call)", lambda: program.run_chunk.lower(state, program.variant_ids)))
    timings = {"setup_s": time.time() - t0}
    bar = tqdm(total=config.episodes, initial=done, desc=f"{programs} agents", unit="ep")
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
    (run_dir / "timings.json").write_text(json.dumps(timings, indent=2))
    if done < config.episodes:
        print(f"stopped at episode {done} of {config.episodes}; --resume continues from the checkpoint")
        return 0
    curves = plot_curves(run_dir)
    write_curves_csv(run_dir)
    print(f"wrote {curves}")
    if not args.no_eval:
        from arbjax import evaluate

        evaluate.main(["--run", str(run_dir)] + (["--no-compile-cache"] if args.no_compile_cache else []))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
