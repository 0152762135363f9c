"""Wall time and success of arbjax's DDPG beside Stable-Baselines3's DDPG on the arbitration task.

Both learn the same task, with the same reward and the same budget:

* arbjax: `learning.make_trainer` (Sec. IV-F pretraining, then DDPG with the hindsight
  relabel of Algorithm 2), the paper's networks, one compiled program vmapped over seeds
  (`paper` row); and, with `--arbjax-nets paper,mlp`, `ddpg.make_train_fns` with plain MLPs of
  the sizes SB3 gets and no pretraining (`mlp` row: the like-for-like network).
* SB3: `stable_baselines3.DDPG` (PyTorch, CPU) on `arbjax.task.gym_adapter.ArbitrationGymEnv`,
  whose per-step combined reward equals the relabel; seeds one after the other.

Budget: SB3 seed i gets `total_timesteps` = the env steps arbjax seed i took (arbjax runs a
fixed number of episodes, which end early at the goal) and `learning_starts` = the steps of
arbjax's warm-up episodes, with `train_freq=1, gradient_steps=1`; so the two make the same
number of env steps and of gradient updates (shown in the table). Hyperparameters shared:
actor and critic learning rates (SB3 has one rate: a subclass gives the actor its own),
gamma, tau, batch size, buffer size, Gaussian action noise std (actions in [-1, 1]^2).

Evaluation: every trained policy, acting deterministically, on the same `--eval-episodes`
episodes: `reset(seed=eval_seed + i)` of the gym adapter for SB3, the same episodes replayed
in pure JAX (`gym_adapter.first_episode_key`) for arbjax. Success: the true goal reached.

arbjax time is split into compile (AOT `lower().compile()` of init and of the training run),
pretraining (the compiled init) and training (the compiled run of all episodes). SB3 time is
its `learn()`; it includes the gym adapter's jitted JAX env step, whose rate alone is printed
in the notes. Usage:

    python benchmarks/vs_sb3.py [--episodes 20] [--seeds 12] [--sb3-seeds 12] [--skip-sb3]

On a GPU machine `--skip-sb3` gives the arbjax rows of that device (SB3 stays a CPU baseline).
"""

from __future__ import annotations

import argparse
import atexit
import dataclasses
import io
import json
import os
import pathlib
import shutil
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from arbjax import compilation, ddpg, sharding, train
from arbjax.run import exported
from arbjax.run.program import TASK_DDPG
from arbjax.task import arbitration, gym_adapter, learning

try:
    from benchmarks import _common, compile_time
except ImportError:  # run as a script from the benchmarks folder
    import _common
    import compile_time

# SB3 MLPs as close to the paper's networks as an MLP gets (see the notes of the table):
# actor: head 3 x 32 -> 3 x 16 -> tanh; critic: head 3 x 32 -> 2 x 128.
_CACHE_READ = "/jax/compilation_cache/cache_retrieval_time_sec"
MLP_ACTOR = (32, 32, 32, 16, 16, 16)
MLP_CRITIC = (32, 32, 32, 128, 128)


@dataclasses.dataclass
class Run:
    """What one implementation did for a set of seeds (times in seconds)."""

    name: str
    networks: str
    seeds: int
    env_steps: np.ndarray  # (seeds,) int
    updates: np.ndarray  # (seeds,) int
    compile_s: float | None
    pretrain_s: float | None
    train_s: float
    success: np.ndarray  # (seeds,) float, eval success rate per seed
    extrapolated_from: int | None = None
    env_s: float | None = None  # SB3 rows: the part of train_s its gym env steps took (measured rate)
    devices: int = 1  # devices the seeds were split over
    device: str = ""  # e.g. "cpu" or "NVIDIA H100 80GB HBM3"
    cache_reads_s: list[float] | None = None  # warm rows: each program's read from the compilation cache
    run_form: str | None = None  # arbjax rows: "two-loops" or "one-loop" (`run_form`)

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in out.items()}

    @classmethod
    def from_json(cls, data: dict) -> Run:
        arrays = {"env_steps", "updates", "success"}
        return cls(**{k: (np.asarray(v) if k in arrays else v) for k, v in data.items()})


def ddpg_config(args, episode_length: int) -> ddpg.DDPGConfig:
    return TASK_DDPG.replace(episode_length=episode_length,
        num_episodes=args.episodes, warmup_episodes=args.warmup_episodes, actor_delay_episodes=0,
        updates_per_step=1, buffer_size=args.buffer_size, batch_size=args.batch_size,
        actor_hidden=MLP_ACTOR, critic_hidden=MLP_CRITIC, actor_lr=args.actor_lr,
        critic_lr=args.critic_lr, gamma=args.gamma, tau=args.tau, exploration_noise=args.noise,
        unroll=args.unroll)


def run_form(args, seeds: int) -> str:
    """The run program's form for `seeds` seeds: `--run-form`, or where that is `auto`, two loops
    only on a CPU with several seeds. On a CPU the warm-up's masked updates cost compute in
    proportion to the seeds; with one seed, or on an accelerator, the smaller program's compile
    and executable read gain more than that (docs/performance.md, "Against Stable-Baselines3")."""
    if args.run_form != "auto":
        return args.run_form
    return "two-loops" if jax.default_backend() == "cpu" and seeds > 1 else "one-loop"


def start_episode(form: str) -> int | None:
    """The run's `start_episode` for a form. `two-loops`: a known start (0), so the warm-up
    episodes are a loop of their own without the update; `one-loop`: none, the main job's chunk
    form, every step's update computed and masked in the warm-up (the env step once in the
    program, not twice). The same updates; XLA may round the two programs differently in the last
    bits."""
    forms = {"two-loops": 0, "one-loop": None}
    if form not in forms:
        raise ValueError(f"run form {form!r}: choose from {', '.join(forms)}")
    return forms[form]


def saved_run_args(record: dict) -> dict:
    """The budget and hyperparameters (`_RUN_ARGS`) of a `--save-json` record. A record from
    before `--run-form` ran two loops."""
    args = dict(record["args"])
    args.setdefault("run_form", "two-loops")
    missing = [name for name in _RUN_ARGS if name not in args]
    if missing:
        raise ValueError(f"the saved run's args lack {', '.join(missing)}")
    return {name: args[name] for name in _RUN_ARGS}


def make_arbjax(arb_env, args, networks: str, form: str):
    """(init(keys) -> states, run(states) -> (states, metrics), actor apply, shapes(keys) -> the
    states' shapes without tracing the pretraining), all vmapped; the run of `form`
    (`start_episode`)."""
    start = start_episode(form)
    config = ddpg_config(args, arb_env.env.config.episode_length)
    combined = jnp.int32(arbitration.VARIANTS.index("combined"))
    if networks == "paper":
        pretrain = learning.PretrainConfig(episodes=args.pretrain_episodes, head_steps=args.pretrain_steps,
                                              actor_steps=args.pretrain_steps)
        trainer = learning.make_trainer(arb_env, config, pretrain)
        init = jax.vmap(lambda key: trainer.init(key, combined))
        run = jax.vmap(lambda s: trainer.run_episodes(s, combined, args.episodes, start_episode=start))
        return init, run, arbitration.Actor().apply, jax.vmap(lambda key: trainer.init_shapes(key, combined))
    fns = ddpg.make_train_fns(config, arb_env, relabel=arb_env.relabel(combined))
    actor = ddpg.make_networks(config, arb_env.observation_size, arb_env.action_size).actor
    init = jax.vmap(fns.init)
    return init, jax.vmap(lambda s: fns.run_episodes(s, args.episodes, start)), actor.apply, init


def run_program_sizes(arb_env, args, seeds: int, form: str) -> dict[str, int]:
    """{platform: StableHLO ops} of the paper networks' run program for `seeds` seeds in `form`,
    lowered on the state's shapes alone (`compile_time.op_count`), for the CPU and for CUDA."""
    _, run, _, shapes_of = make_arbjax(arb_env, args, "paper", form)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(args.seed), i))(jnp.arange(seeds))
    traced = jax.jit(run, compiler_options=dict(sharding.LOOP_COMPILER_OPTIONS)).trace(jax.eval_shape(shapes_of, keys))
    return {platform: compile_time.op_count(traced.lower(lowering_platforms=(platform,))) for platform in ("cpu", "cuda")}


def make_evaluate(arb_env, actor_apply):
    """success(params stacked over seeds, keys (E,)) -> (seeds, E): deterministic rollouts."""
    core = gym_adapter.make_core(arb_env)
    horizon = arb_env.env.config.episode_length

    def episode(params, key):
        def body(carry, _):
            s, done, success = carry
            nxt, _, _ = core.step(s, actor_apply(params, s.obs), 1.0)
            reached = nxt.info["terminated"] * nxt.base.metrics["goal_reached"]
            success = jnp.maximum(success, (1.0 - done) * reached)
            s = jax.tree.map(lambda old, new: jnp.where(done > 0, old, new), s, nxt)
            return (s, jnp.maximum(done, nxt.done), success), None

        zero = jnp.float32(0.0)
        return jax.lax.scan(body, (core.reset(key), zero, zero), None, length=horizon)[0][2]

    return jax.jit(jax.vmap(jax.vmap(episode, (None, 0)), (0, None)))


def eval_keys(args) -> jax.Array:
    return jnp.stack([gym_adapter.first_episode_key(args.eval_seed + i) for i in range(args.eval_episodes)])


def run_arbjax(arb_env, args, networks: str, seeds: int, warm: bool = False) -> tuple[Run, np.ndarray]:
    """Trains `seeds` agents in one compiled program; returns the run and per-seed warm-up steps.

    The programs are compiled as the main job compiles its own (`arbjax.run.exported`): a cold
    row exports them and fills the persistent cache; a `warm` row, run after the cold one,
    reads the kept programs and loads their executables from that cache.
    """
    form = run_form(args, seeds)
    init, run, actor_apply, shapes_of = make_arbjax(arb_env, args, networks, form)
    base = jax.random.PRNGKey(args.seed)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(seeds))
    # Seeds split over the devices (one per core on a CPU), where they divide evenly.
    devices = args.devices if seeds % args.devices == 0 else 1
    split = sharding.program_sharding(sharding.make_mesh(devices))
    keys = jax.device_put(keys, split)
    # Each row compiles or reads back its programs as a new process would, none from memory. The
    # earlier rows' executables are freed here, before the clock starts: a new process has none
    # to free.
    exported.forget()
    start = time.perf_counter()
    key = ("vs_sb3", networks, seeds, devices, args.unroll, form, {n: getattr(args, n) for n in _RUN_ARGS},
           exported.env_key(arb_env))
    quiet = io.StringIO()  # the compile lines of arbjax.compilation; this benchmark prints its own
    reads: list[float] = []  # JAX's own timing of each executable read from the persistent cache

    def on_read(event: str, seconds: float, **_) -> None:
        if event == _CACHE_READ:
            reads.append(round(seconds, 2))

    jax.monitoring.register_event_duration_secs_listener(on_read)
    # The two programs compile side by side, as the main job's do (`arbjax.compilation.ahead`).
    init_label = f"vs_sb3 {networks} x{seeds} init"
    init_c = compilation.ahead(exported.compile_exported, init_label,
                               jax.jit(init, in_shardings=split, out_shardings=split), (keys,), key, None, quiet)
    # The state's shapes as the main job reads them: the kept init program's outputs, else a trace.
    state_shape = exported.output_shapes(init_label, (keys,), key)
    if state_shape is None:
        state_shape = jax.eval_shape(shapes_of, keys)
    options = dict(sharding.LOOP_COMPILER_OPTIONS)
    # The run program draws with the process's PRNG lowering (on a GPU one kernel a draw,
    # `compilation.configure`; a CPU lowers it one way only): on a GPU it runs once, for well
    # under a second, so its compile and executable read are what count. The main job's chunk,
    # run ten times over, draws without (docs/performance.md, "Against Stable-Baselines3").
    run_c = exported.compile_exported(f"vs_sb3 {networks} x{seeds} run",
                                      jax.jit(run, in_shardings=split, out_shardings=split, compiler_options=options),
                                      (state_shape,), key, compiler_options=options, out=quiet)
    init_c = init_c.result()
    compile_s = time.perf_counter() - start
    jax.monitoring.unregister_event_duration_listener(on_read)
    if warm and quiet.getvalue().count("(from the cache)") < 2:
        raise RuntimeError(f"the warm {networks} x{seeds} row compiled instead of loading: {quiet.getvalue()}")
    start = time.perf_counter()
    state = jax.block_until_ready(init_c(keys))
    pretrain_s = time.perf_counter() - start
    start = time.perf_counter()
    state, metrics = jax.block_until_ready(run_c(state))
    train_s = time.perf_counter() - start
    success = make_evaluate(arb_env, actor_apply)(state.actor_params, eval_keys(args))
    lengths = np.asarray(metrics["episode_length"])  # (seeds, episodes)
    name = "arbjax (JAX)" + (f", unroll {args.unroll}" if args.unroll > 1 else "") + (", warm" if warm else "")
    result = Run(name=name, networks="paper" if networks == "paper" else "MLP", seeds=seeds, devices=devices,
                 env_steps=np.asarray(state.env_steps),
                 updates=np.asarray(state.num_updates), compile_s=compile_s,
                 pretrain_s=pretrain_s if networks == "paper" else None, train_s=train_s,
                 success=np.asarray(success).mean(axis=1), device=_device_name(),
                 cache_reads_s=sorted(reads) if warm else None, run_form=form)
    return result, lengths[:, : args.warmup_episodes].sum(axis=1)


def run_sb3(arb_env, args, seed: int, total_steps: int, learning_starts: int) -> tuple[float, int, float]:
    """One SB3 DDPG run (impure): (learn seconds, gradient updates, eval success rate)."""
    import torch
    from stable_baselines3 import DDPG
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.noise import NormalActionNoise

    class TwoRateDDPG(DDPG):
        """SB3's DDPG with its own actor learning rate (SB3 sets one rate on both optimisers)."""

        def __init__(self, *a, actor_lr: float, **kw):
            self._actor_lr = actor_lr
            super().__init__(*a, **kw)

        def _update_learning_rate(self, optimizers) -> None:
            super()._update_learning_rate(optimizers)
            for group in self.actor.optimizer.param_groups:
                group["lr"] = self._actor_lr

    env = gym_adapter.ArbitrationGymEnv(arb_env, variant="combined")
    torch.set_num_threads(args.torch_threads)
    torch.manual_seed(seed)
    model = TwoRateDDPG(
        "MlpPolicy", env, actor_lr=args.actor_lr, learning_rate=args.critic_lr,
        buffer_size=args.buffer_size, learning_starts=learning_starts, batch_size=args.batch_size,
        tau=args.tau, gamma=args.gamma, train_freq=1, gradient_steps=1,
        action_noise=NormalActionNoise(np.zeros(2), args.noise * np.ones(2)),
        policy_kwargs=dict(net_arch=dict(pi=list(MLP_ACTOR), qf=list(MLP_CRITIC))),
        device="cpu", seed=seed, verbose=0)
    for group in model.actor.optimizer.param_groups:
        group["lr"] = args.actor_lr
    model.set_logger(Logger(folder=None, output_formats=[]))  # SB3's own would make an empty SB3-<date> folder in /tmp each run
    start = time.perf_counter()
    model.learn(total_timesteps=int(total_steps))
    learn_s = time.perf_counter() - start
    eval_env = gym_adapter.ArbitrationGymEnv(arb_env, variant="combined")
    successes = []
    for i in range(args.eval_episodes):
        obs, _ = eval_env.reset(seed=args.eval_seed + i)
        done, info = False, {}
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = eval_env.step(action)
            done = terminated or truncated
        successes.append(float(info["is_success"]))
    return learn_s, int(model._n_updates), float(np.mean(successes))


def adapter_timings(arb_env, steps: int = 400) -> tuple[float, float]:
    """(seconds to compile the gym adapter's reset and step, its env steps/s afterwards)."""
    env = gym_adapter.ArbitrationGymEnv(arb_env)
    start = time.perf_counter()
    env.reset(seed=0)
    env.step(np.zeros(2, np.float32))
    compile_s = time.perf_counter() - start
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        if terminated or truncated:
            env.reset()
    return compile_s, steps / (time.perf_counter() - start)


def _fmt_s(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}"


def table_rows(runs: list[Run], sb3: dict[int, Run]) -> list[list[str]]:
    rows = []
    for r in runs:
        steps, updates = int(r.env_steps.sum()), int(r.updates.sum())
        ref = sb3.get(r.seeds)
        ratio = ratio_total = ratio_learner = "-"
        if ref is not None and r is not ref:
            # SB3's seconds per env step over this row's: the plain time ratio where the steps
            # match (SB3's budget is that of the first arbjax networks), fair where they do not.
            sb3_here = ref.train_s / ref.env_steps.sum() * steps
            ratio = f"{sb3_here / r.train_s:.1f}x"
            ratio_total = f"{sb3_here / (r.train_s + (r.compile_s or 0.0) + (r.pretrain_s or 0.0)):.1f}x"
            if ref.env_s is not None:  # as if SB3's env cost nothing: its learner alone
                ratio_learner = f"{(ref.train_s - ref.env_s) / ref.env_steps.sum() * steps / r.train_s:.1f}x"
        seeds = str(r.seeds) if r.extrapolated_from is None else f"{r.seeds} (extrapolated from {r.extrapolated_from})"
        spread = f" ± {r.success.std(ddof=1):.2f}" if r.success.size > 1 else ""
        where = r.device + (f" x{r.devices}" if r.devices > 1 else "")
        rows.append([r.name, where, r.networks, seeds, f"{steps:,}", f"{updates:,}", _fmt_s(r.compile_s),
                     _fmt_s(r.pretrain_s), f"{r.train_s:.1f}", _common.format_rate(steps / r.train_s),
                     ratio, ratio_learner, ratio_total, f"{r.success.mean():.2f}{spread}"])
    return rows


def _forms_note(runs: list[Run], args, saved: bool = False) -> str:
    """Which form each arbjax row's run program took (`run_form`); `saved`: the rows are a
    `--rows-from` record's, so its command, not this one, chose the form."""
    described = {"two-loops": "the warm-up episodes a loop of their own, without updates",
                 "one-loop": "one loop, the warm-up's updates computed and masked",
                 None: "a form the record does not say"}
    forms: dict[str | None, list[str]] = {}
    for r in runs:
        if not r.name.startswith("SB3"):
            label = f"{r.networks} x{r.seeds}"
            rows = forms.setdefault(r.run_form or (None if args.run_form == "auto" else args.run_form), [])
            if label not in rows:
                rows.append(label)
    if not forms:
        return ""
    how = "as the saved run made it" if saved else f"`--run-form {args.run_form}`"
    return (f" arbjax's run program ({how}): "
            + "; ".join(f"{described[f]} ({', '.join(rows)})" for f, rows in forms.items()) + ".")


def _cache_reads_note(runs: list[Run]) -> str:
    """What the warm rows' compile spent reading executables from the cache (JAX's own timing)."""
    rows = [f"{r.networks} x{r.seeds} {' / '.join(f'{s:.2f}' for s in r.cache_reads_s)} s"
            for r in runs if r.cache_reads_s]
    if not rows:
        return ""
    return (" Of a warm row's compile, reading each executable from the persistent cache took (JAX's "
            f"`{_CACHE_READ}`; init and run read side by side): " + ", ".join(rows) + ".")


def parameter_counts(arb_env, args) -> dict[str, int]:
    """Parameters of the paper's and the MLP actor and critic (the head counted once in each)."""
    config = ddpg_config(args, arb_env.env.config.episode_length)
    key = jax.random.PRNGKey(0)
    paper = arbitration.make_networks(config, arb_env.observation_size)
    mlp = ddpg.make_networks(config, arb_env.observation_size, arb_env.action_size)
    count = lambda p: sum(int(np.size(x)) for x in jax.tree.leaves(p))  # noqa: E731
    return {"paper_actor": count(paper.actor.init(key)), "paper_critic": count(paper.critic.init(key)),
            "mlp_actor": count(mlp.actor.init(key)), "mlp_critic": count(mlp.critic.init(key))}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--episodes", type=int, default=20, help="training episodes per seed (80 steps at most)")
    parser.add_argument("--warmup-episodes", type=int, default=train.PRESETS["paper"].ddpg.warmup_episodes,
                        help="episodes before the first update")
    parser.add_argument("--seeds", type=int, default=12, help="seeds of the many-seed rows")
    parser.add_argument("--sb3-seeds", type=int, default=12,
                        help="SB3 seeds really run for the many-seed row; fewer are extrapolated to --seeds")
    parser.add_argument("--torch-threads", type=int, default=1,
                        help="PyTorch intra-op threads for SB3 (SB3's advice for small nets on a CPU: 1; on a "
                             "shared 2-core host 2 threads made each 128 x 32 linear layer ~40x slower)")
    parser.add_argument("--skip-sb3", action="store_true", help="arbjax rows only (e.g. on a GPU machine)")
    parser.add_argument("--skip-one-seed", action="store_true",
                        help="arbjax: only the --seeds rows, not the one-seed rows (with --skip-sb3)")
    parser.add_argument("--unroll", type=int, default=1, help="arbjax: DDPGConfig.unroll (the step scan's)")
    parser.add_argument("--run-form", choices=("auto", "two-loops", "one-loop"), default="auto",
                        help="arbjax's run program: the warm-up episodes a loop of their own (two-loops), or "
                             "one loop whose warm-up updates are masked (one-loop, the main job's chunk); auto: "
                             "two-loops only on a CPU with several seeds, else one-loop (docs/performance.md)")
    parser.add_argument("--arbjax-nets", default="paper,mlp", help="comma-separated: paper, mlp")
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--eval-seed", type=int, default=10_000)
    # Hyperparameter defaults: the `paper` training preset's (pretraining: the `cpu` preset's sizes).
    paper, cpu = train.PRESETS["paper"], train.PRESETS["cpu"]
    parser.add_argument("--batch-size", type=int, default=paper.ddpg.batch_size)
    parser.add_argument("--buffer-size", type=int, default=paper.ddpg.buffer_size)
    parser.add_argument("--actor-lr", type=float, default=paper.ddpg.actor_lr)
    parser.add_argument("--critic-lr", type=float, default=paper.ddpg.critic_lr)
    parser.add_argument("--gamma", type=float, default=paper.ddpg.gamma)
    parser.add_argument("--tau", type=float, default=paper.ddpg.tau)
    parser.add_argument("--noise", type=float, default=paper.ddpg.exploration_noise, help="Gaussian action noise std")
    parser.add_argument("--pretrain-episodes", type=int, default=cpu.pretrain_episodes)
    parser.add_argument("--pretrain-steps", type=int, default=cpu.pretrain_steps)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--devices", type=int, default=1,
                        help="devices the arbjax seeds are sharded over (on a CPU: that many host devices, one "
                             "per core, are made before JAX starts)")
    parser.add_argument("--save-json", default=None, help="also write every row's figures to this JSON file")
    parser.add_argument("--sb3-from", default=None,
                        help="a --save-json file of a run with SB3 rows (e.g. the CPU run): ratios against its SB3 "
                             "rows, for a --skip-sb3 run on another device")
    parser.add_argument("--rows-from", default=None,
                        help="a --save-json file of a --skip-sb3 run (e.g. on a GPU machine): render its arbjax rows "
                             "against --sb3-from's SB3 rows instead of training (nothing runs)")
    parser.add_argument("--sizes-only", action="store_true",
                        help="print the paper run program's StableHLO ops (CPU and CUDA) in each --run-form, for "
                             "one seed and --seeds, lowered on shapes alone; nothing trains")
    parser.add_argument("--no-append", action="store_true", help="print only, record nothing (benchmarks/results, README.md)")
    args = parser.parse_args(argv)
    nets = tuple(n for n in args.arbjax_nets.split(",") if n)
    if not nets or any(n not in ("paper", "mlp") for n in nets):
        parser.error(f"--arbjax-nets={args.arbjax_nets!r}: choose from paper, mlp")
    if (not args.skip_sb3 and not 1 <= args.sb3_seeds <= args.seeds) or args.warmup_episodes > args.episodes:
        parser.error("need 1 <= --sb3-seeds <= --seeds and --warmup-episodes <= --episodes")

    if args.devices > 1:  # on a CPU: one JAX device per core, made before JAX starts its backend
        train.set_cpu_devices(args.devices, explicit=False)
    if args.skip_one_seed and not args.skip_sb3:
        parser.error("--skip-one-seed needs --skip-sb3 (the SB3 rows are compared with both)")
    if args.sb3_from and not args.skip_sb3:
        parser.error("--sb3-from needs --skip-sb3")
    if args.rows_from and not (args.sb3_from and args.skip_sb3):
        parser.error("--rows-from needs --skip-sb3 and --sb3-from")
    load_start = os.getloadavg()[0]
    if not args.rows_from:  # before any compile: the cold rows fill a fresh persistent cache, the warm rows load it
        cache_dir = tempfile.mkdtemp(prefix="arbjax-vs-sb3-cache-")
        atexit.register(shutil.rmtree, cache_dir, ignore_errors=True)  # the run's own, so not left in /tmp
        jax.config.update("jax_compilation_cache_dir", cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        compilation.enable_cache()  # that folder (set above), and the compile messages' cache counts
    arb_env = gym_adapter.default_arb_env()
    if args.sizes_only:
        for seeds in (1, args.seeds):
            for form in ("two-loops", "one-loop"):
                print(f"paper x{seeds} {form}: " + ", ".join(
                    f"{platform} {ops} ops" for platform, ops in run_program_sizes(arb_env, args, seeds, form).items()))
        return 0
    runs: list[Run] = []
    warmup_steps = {}
    rows_record = None
    if args.rows_from:  # render a saved run: its own command, date and device go in the notes
        rows_record = json.loads(pathlib.Path(args.rows_from).read_text())
        try:
            saved = saved_run_args(rows_record)
        except ValueError as err:
            parser.error(f"--rows-from={args.rows_from}: {err}")
        for name, value in saved.items():  # the saved run's budget and hyperparameters describe its rows
            setattr(args, name, value)
        runs = [Run.from_json(d) for d in rows_record["runs"] if not d["name"].startswith("SB3")]
    for seeds in () if args.rows_from else ((args.seeds,) if args.skip_one_seed else (1, args.seeds)):
        for net in nets:
            for warm in (False, True):
                run, warmup = run_arbjax(arb_env, args, net, seeds, warm=warm)
                runs.append(run)
                if warm:  # the same program from the cache: the same agents
                    cold = runs[-2]
                    if not (np.array_equal(cold.env_steps, run.env_steps) and np.array_equal(cold.success, run.success)):
                        raise RuntimeError(f"{net} x{seeds}: the warm row trained other agents than the cold one")
                else:
                    warmup_steps[(net, seeds)] = warmup
                print(f"{run.name} {net} x{seeds}: compile {run.compile_s:.1f} s, pretrain {_fmt_s(run.pretrain_s)} "
                      f"s, train {run.train_s:.1f} s, {int(run.env_steps.sum())} steps, success "
                      f"{run.success.mean():.2f}"
                      + (f", cache reads {run.cache_reads_s} s" if run.cache_reads_s else ""), flush=True)

    sb3: dict[int, Run] = {}
    notes_sb3 = ""
    if not args.skip_sb3:
        import torch

        # Compiled before SB3 starts, so that no seed's learn() time holds the adapter's compile.
        adapter_compile_s, adapter_rate = adapter_timings(arb_env)
        # The budget of SB3 seed i: the env steps and warm-up steps of arbjax seed i (first nets).
        ref = next(r for r in runs if r.networks.lower() == nets[0] and r.seeds == args.seeds)
        warm = warmup_steps[(nets[0], args.seeds)]
        times, steps, updates, success = [], [], [], []
        for i in range(args.sb3_seeds):
            learn_s, n_updates, ok = run_sb3(arb_env, args, args.seed + i, int(ref.env_steps[i]), int(warm[i]))
            times.append(learn_s)
            steps.append(int(ref.env_steps[i]))
            updates.append(n_updates)
            success.append(ok)
            print(f"SB3 seed {i}: learn {learn_s:.1f} s, {steps[-1]} steps, {n_updates} updates, success {ok:.2f}",
                  flush=True)
        steps, updates = np.asarray(steps), np.asarray(updates)
        sb3_device = f"CPU (PyTorch, {torch.get_num_threads()} thread{'s' * (torch.get_num_threads() > 1)})"
        sb3[1] = Run("SB3 DDPG (PyTorch, CPU)", "MLP", 1, steps[:1], updates[:1], None, None, times[0],
                     np.asarray(success[:1]), device=sb3_device)
        if args.sb3_seeds == args.seeds:
            many = Run("SB3 DDPG (PyTorch, CPU)", "MLP", args.seeds, steps, updates, None, None, float(np.sum(times)),
                       np.asarray(success), device=sb3_device)
        else:  # seconds per step of the seeds run, times the steps of all arbjax seeds
            per_step = float(np.sum(times) / steps.sum())
            many = Run("SB3 DDPG (PyTorch, CPU)", "MLP", args.seeds, ref.env_steps, ref.env_steps - warm,
                       None, None, per_step * float(ref.env_steps.sum()), np.asarray(success),
                       extrapolated_from=args.sb3_seeds, device=sb3_device)
        sb3[args.seeds] = many
        for r in sb3.values():  # what SB3's env steps cost at the adapter's own measured rate
            r.env_s = float(r.env_steps.sum()) / adapter_rate
        runs = [sb3[1]] + [r for r in runs if r.seeds == 1] + [many] + [r for r in runs if r.seeds == args.seeds]
        notes_sb3 = (
            f" SB3 {_sb3_version()} with torch {torch.__version__} (intra-op threads: {torch.get_num_threads()}), seeds run "
            f"one after the other; SB3 seed i gets the env steps and warm-up steps arbjax's `{nets[0]}` seed i took. "
            + ("" if args.sb3_seeds == args.seeds else
               f"The {args.seeds}-seed SB3 row is EXTRAPOLATED: {args.sb3_seeds} seeds were run, and their seconds "
               f"per env step are multiplied by the env steps of all {args.seeds} arbjax seeds; its success is the "
               f"mean over the {args.sb3_seeds} seeds run. ")
            + f"The gym adapter alone steps at {adapter_rate:.0f} env steps/s (one jitted JAX call per step), "
            f"part of SB3's time; its compile ({adapter_compile_s:.1f} s) ran before SB3 and is in no row.")

    if args.sb3_from:
        saved = json.loads(pathlib.Path(args.sb3_from).read_text())
        for data in saved["runs"]:
            if data["name"].startswith("SB3"):
                ref = Run.from_json(data)
                sb3[ref.seeds] = ref
        if not sb3:
            parser.error(f"--sb3-from={args.sb3_from}: the file holds no SB3 rows")
        runs = [r for n in sorted(sb3) for r in ([sb3[n]] + [x for x in runs if x.seeds == n])]
        if rows_record is not None:
            notes_sb3 += (f" The arbjax rows are read from `{args.rows_from}`, written by `{rows_record['command']}` "
                          f"on {rows_record['date']} on {rows_record['host']}; nothing was trained by this command.")
        notes_sb3 += (f" SB3 rows are read from `{args.sb3_from}` (written by `{saved['command']}` on "
                     f"{saved['date']}, {saved['host']}); the speed-ups divide their seconds per env step by "
                     "this run's.")

    headers = ["implementation", "device", "networks", "seeds", "env steps (all seeds)", "updates (all seeds)",
               "compile (s)", "pretrain (s)", "train (s)", "env steps/s in training",
               "speed-up vs SB3, train", "speed-up vs SB3's learner alone, train",
               "speed-up vs SB3, compile + pretrain + train", "eval success (mean ± sd over seeds)"]
    table = _common.markdown_table(headers, table_rows(runs, sb3))
    n = parameter_counts(arb_env, args)
    print(table)
    notes = (
        f"{args.episodes} training episodes per seed (at most 80 steps each; episodes end at the goal), "
        f"{args.warmup_episodes} warm-up episodes, one update per env step after them (actor and critic from the "
        f"first update: arbjax's presets hold the actor back for {train.PRESETS['paper'].ddpg.actor_delay_episodes} "
        "episodes more, which SB3 cannot, so that is off here); batch "
        f"{args.batch_size}, "
        f"buffer {args.buffer_size:,}, actor lr {args.actor_lr:g}, critic lr {args.critic_lr:g}, "
        f"gamma {args.gamma:g}, tau {args.tau:g}, Gaussian action noise std {args.noise:g}; reward: combined "
        f"(R_agree + R_speed + R_env). Eval: {args.eval_episodes} deterministic episodes, the same ones for "
        f"every policy (gym seeds {args.eval_seed}..{args.eval_seed + args.eval_episodes - 1}). "
        "arbjax compile = AOT compile of init and of the whole training run, as the main job compiles its programs "
        "(`arbjax.run.exported`): cold rows export them and fill an empty persistent compilation cache (a fresh "
        "folder), the `warm` rows after them read the kept programs (no trace; the state's shapes are the kept "
        "init program's outputs) and load the executables from that cache, and train the same agents again; pretrain = the compiled init "
        f"(Sec. IV-F, {args.pretrain_episodes} rollouts, {args.pretrain_steps} steps per stage; `paper` only); "
        "train = the compiled run of all episodes. Networks: `paper` = the paper's actor (frozen pretrained "
        "head 3x32 on s_t without a^H, then [head, a^H] -> 3x16 -> tanh) and critic (frozen head, then "
        "[head, a^H, a^S] -> 2x128); `MLP` = plain MLPs actor 17 -> 32-32-32-16-16-16 -> 2 (tanh), critic "
        "19 -> 32-32-32-128-128 -> 1, the same depth and widths without the frozen shared head, the a^H skip "
        f"input or pretraining, which SB3's net_arch cannot express ({n['mlp_actor']:,} / {n['mlp_critic']:,} "
        f"actor / critic parameters against the paper's {n['paper_actor']:,} / {n['paper_critic']:,}). "
        "Speed-up: SB3's seconds per env step over the row's, in training alone, in training with SB3's env "
        "steps taken out (SB3's learn() minus its env steps at the gym adapter's own measured rate: SB3 as if "
        "its env cost nothing, an upper bound on any gym env's help), and with the row's compile "
        "and pretraining added (the plain time ratio where the env steps match). SB3 also differs in: uniform random actions during its warm-up "
        "(arbjax acts with actor + noise), PyTorch's default layer initialisation (arbjax: small final "
        "layers), reward computed per step (equal to arbjax's hindsight relabel, "
        "tests/test_gym_adapter.py)." + notes_sb3
        + (f" arbjax's seeds are split over {args.devices} devices (`--devices`; a seed count they do not divide "
           "runs on one)." if args.devices > 1 else "")
        + _forms_note(runs, args, saved=bool(args.rows_from))
        + _cache_reads_note(runs)
        + f" Host load average (1 min) at the start and the end: {load_start:.1f}, {os.getloadavg()[0]:.1f}.")
    if args.save_json:
        record = {"command": _common.command_line(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                  "host": _device_name() + ("" if jax.devices()[0].platform != "cpu" else f", {os.cpu_count()} cores"),
                  "args": {name: getattr(args, name) for name in _RUN_ARGS}, "runs": [r.to_json() for r in runs]}
        pathlib.Path(args.save_json).write_text(json.dumps(record, indent=1))
        print(f"wrote {args.save_json}")
    if not args.no_append:
        path = _common.append_results("arbjax DDPG vs Stable-Baselines3 DDPG (benchmarks/vs_sb3.py)",
                                      _common.command_line(), table, notes=notes)
        print(f"appended to {path}")


_RUN_ARGS = ("episodes", "warmup_episodes", "seeds", "batch_size", "buffer_size", "actor_lr", "critic_lr", "gamma",
             "tau", "noise", "pretrain_episodes", "pretrain_steps", "eval_episodes", "eval_seed", "seed", "devices",
             "run_form")


def _device_name() -> str:
    device = jax.devices()[0]
    return "CPU (JAX)" if device.platform == "cpu" else device.device_kind


def _sb3_version() -> str:
    import stable_baselines3

    return stable_baselines3.__version__


if __name__ == "__main__":
    main()
