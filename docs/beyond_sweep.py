"""The validation sweep behind `--preset beyond` (docs/results.md, "Beyond the paper: better than
blending"). Every number it prints is on validation episodes (`--seed 777` by default), never on
the held-out ones (1234) that the docs' Table 1 reports.

    python docs/beyond_sweep.py rules [--out DIR]         # fixed authority rules, no training
    python docs/beyond_sweep.py train [--out DIR] [NAME ...]   # trained candidates (`CANDIDATES`)
    python docs/beyond_sweep.py figure --run RUN --out DIR # learned authority against blending's

`rules` rolls out fixed authorities (Direct control, Linear blending, hindsight optimisation,
full robot authority, and `authority.target_authority`'s "lead" at several angles) in one
compiled program over rules x users x 12 seeds x 100 episodes: it picks the pretraining target's
angle. `train` trains each candidate with `python -m arbjax.train` (training seed 1, so that the
preset's own runs, seed 0, are fresh) and evaluates it with `python -m arbjax.evaluate --seed
777`, then prints `python -m arbjax.diagnostics --compare` of them.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

# The sweep runs from the repository's root.
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from arbjax import env as env_lib  # noqa: E402
from arbjax import evaluate  # noqa: E402
from arbjax.report.tables import USER_LABELS, t_interval  # noqa: E402
from arbjax.run.program import PRESETS, Program  # noqa: E402
from arbjax.task import arbitration, authority  # noqa: E402
from arbjax.task.methods import LEARNED, METHODS  # noqa: E402

LEAD_ANGLES = (15.0, 30.0, 45.0, 60.0)
# "steady_<angle>_<scale>": `authority.target_authority`'s "steady" target, on s_t with the user's
# unsteadiness of memory `--memory`.
STEADY = tuple(f"steady_{a:g}_{c:g}" for a in (15.0, 30.0) for c in (0.25, 0.35, 0.45))
RULES = ("direct", "blend", "hindsight", "robot") + tuple(f"lead_{a:g}" for a in LEAD_ANGLES) + STEADY
KINDS = ("direct", "blend", "hindsight", "robot", "lead", "steady")

# The trained candidates: flags over `--preset paper`. "base" is the full method, the others
# remove or change one ingredient each.
BASE = ["--actor-output", "authority", "--pretrain-target", "lead", "--lead-angle", "30"]
# The second round's winner, the `beyond` preset of that round.
BEYOND2 = ["--actor-output", "authority", "--actor-input", "scores", "--actor-lr", "0.0003"]
RESIDUAL = ["--actor-output", "residual", "--actor-input", "scores", "--actor-lr", "0.0003", "--unsteadiness-memory",
            "0.95", "--pretrain-target", "steady", "--steady-scale", "0.25", "--lead-angle", "15"]
CANDIDATES = {  # in the order they run
    "base": BASE,
    "lead_15": ["--actor-output", "authority", "--pretrain-target", "lead", "--lead-angle", "15"],
    "base_scores": BASE + ["--actor-input", "scores"],
    "no_lead": ["--actor-output", "authority", "--pretrain-target", "blend"],
    "no_authority": ["--pretrain-target", "lead", "--lead-angle", "30"],
    "robot_target": ["--actor-output", "authority"],
    "base_lr1e-4": BASE + ["--actor-lr", "0.0001"],
    "paper": [],
    # The second round, around the first round's winner (base_scores).
    "scores_lr1e-4": BASE + ["--actor-input", "scores", "--actor-lr", "0.0001"],
    "scores_lr3e-4": BASE + ["--actor-input", "scores", "--actor-lr", "0.0003"],
    "scores_100ep": BASE + ["--actor-input", "scores", "--episodes", "100"],
    # The third round: the user's unsteadiness in s_t, and the "steady" target that reads it
    # (its memory, scale and angle from `rules --memory 0.95` and `--memory 0.9`).
    "m95_s25": BEYOND2 + ["--unsteadiness-memory", "0.95", "--pretrain-target", "steady", "--steady-scale", "0.25",
                          "--lead-angle", "15"],
    "m90_s35": BEYOND2 + ["--unsteadiness-memory", "0.9", "--pretrain-target", "steady", "--steady-scale", "0.35",
                          "--lead-angle", "15"],
    "m95_s35": BEYOND2 + ["--unsteadiness-memory", "0.95", "--pretrain-target", "steady", "--steady-scale", "0.35",
                          "--lead-angle", "15"],
    "m95_s25_lr1e-4": BEYOND2[:-1] + ["0.0001", "--unsteadiness-memory", "0.95", "--pretrain-target", "steady",
                                      "--steady-scale", "0.25", "--lead-angle", "15"],
    "m95_lead": BEYOND2 + ["--unsteadiness-memory", "0.95", "--pretrain-target", "lead", "--lead-angle", "30"],
    # The fourth round: DDPG refines the steady rule within a bound (`--actor-output residual`),
    # since with a free authority (m95_s25) it trades the Noisy users for Biased again.
    "res_b20": RESIDUAL + ["--residual-bound", "0.2"],
    "res_b10": RESIDUAL + ["--residual-bound", "0.1"],
}


def rule_spec(name: str) -> tuple[int, float, float]:
    """(kind index in `KINDS`, lead angle, steady scale) of a rule's name."""
    kind, *args = name.split("_")
    angle = float(args[0]) if args else 30.0
    return KINDS.index(kind), angle, float(args[1]) if len(args) > 1 else 0.35


def rule_action(rule: jax.Array, angle: jax.Array, scale: jax.Array, s, num_goals: int) -> jax.Array:
    """a^S of fixed rule `rule` (`KINDS`: 0 direct, 1 blend, 2 hindsight, 3 robot, 4 lead at
    `angle`, 5 steady at `angle` and `scale`)."""
    a_h, sub, b = authority.split_state(s.obs, num_goals)

    def target(name, **kw):
        return authority.authority_action(authority.target_authority(sub, b, name, angle, **kw)[..., None],
                                          a_h, sub, b)

    blend = authority.authority_action(authority.blend_weight(b)[..., None], a_h, sub, b)
    steady = target("steady", unsteadiness=s.unsteadiness, steady_scale=scale)
    options = jnp.stack([a_h, blend, authority.hindsight_action(a_h, sub, b), authority.predicted(sub, b),
                         target("lead"), steady])
    return options[rule]


def rules_sweep(seed: int, seeds: int, episodes: int, memory: float) -> str:
    program = Program(PRESETS["paper"].replace(unsteadiness_memory=memory))
    arb = program.arbitration_env(arbitration.EVAL_USERS)
    g, horizon, dt = arb.num_goals, arb.env.config.episode_length, arb.env.config.dt
    spec = np.asarray([rule_spec(r) for r in RULES], np.float32)
    kind, angle, scale = spec[:, 0].astype(np.int32), spec[:, 1], spec[:, 2]

    def rollout(rule, ang, sc, user, key):
        s = arb.reset_with_user(key, user)

        def body(s, _):
            nxt = arb.step(s, rule_action(rule, ang, sc, s, g))
            alive = 1.0 - s.done
            nxt = env_lib.hold_when_done(s, nxt)
            return nxt, {"pos": s.base.obs.gripper_pos, "next_pos": nxt.base.obs.gripper_pos, "alive": alive,
                         "collision": nxt.metrics["collision"], "boundary": nxt.metrics["boundary"],
                         "multimodal": jnp.zeros(())}

        final, trace = jax.lax.scan(body, s, None, length=horizon)
        success = final.base.metrics["goal_reached"] * final.base.info["terminated"]
        return evaluate.episode_stats(trace, success, dt)

    users = np.arange(len(arbitration.EVAL_USERS))
    grid = np.stack(np.meshgrid(users, np.arange(seeds), np.arange(episodes), indexing="ij"), -1).reshape(-1, 3)
    base = jax.random.PRNGKey(seed)  # the keys of `evaluate.run_evaluation`: (user, seed, episode)
    keys = jax.vmap(lambda u, s, e: jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(base, u), s), e))(
        *(jnp.asarray(grid[:, i]) for i in range(3)))
    run = jax.jit(jax.vmap(jax.vmap(rollout, in_axes=(None, None, None, 0, 0)), in_axes=(0, 0, 0, None, None)))
    t0 = time.time()
    stats = jax.device_get(run(jnp.asarray(kind), jnp.asarray(angle), jnp.asarray(scale), jnp.asarray(grid[:, 0]),
                               keys))
    lines = [f"rules x {len(users)} users x {seeds} seeds x {episodes} episodes, seed {seed}, unsteadiness "
             f"memory {memory:g}, "
             f"{jax.devices()[0].device_kind}, {time.time() - t0:.1f} s", "",
             "| rule | " + " | ".join(USER_LABELS[u] for u in arbitration.EVAL_USERS) + " | mean |",
             "|---" * (len(users) + 2) + "|"]
    for ri, r in enumerate(RULES):
        cells, means = [], []
        for ui in users:
            sel = grid[:, 0] == ui
            per_seed = stats["success"][ri][sel].reshape(seeds, episodes).mean(1)
            col = stats["collision"][ri][sel].mean()
            m, h = t_interval(100 * per_seed)
            means.append(per_seed)
            cells.append(f"{m:.1f} ± {h:.1f}% ({100 * col:.1f})")
        m, h = t_interval(100 * np.mean(means, 0))
        lines.append(f"| {r} | " + " | ".join(cells) + f" | {m:.1f} ± {h:.1f}% |")
    return "\n".join(lines)


def summary(ev, methods: tuple[str, ...] = ("combined", "env", "blend", "hindsight")) -> list[str]:
    """Markdown rows: per method, success (collisions) per user over the seeds with 95% intervals,
    and the mean over the six users (per seed, then the interval over seeds)."""
    rows = []
    for m in methods:
        if m not in ev.methods:
            continue
        mi = ev.methods.index(m)
        per_seed = 100 * ev.stats["success"][:, mi].mean(-1)  # (U, S)
        cells = []
        for ui in range(len(ev.users)):
            mean, half = t_interval(per_seed[ui])
            cells.append(f"{mean:.1f} ± {half:.1f}% ({100 * ev.stats['collision'][ui, mi].mean():.1f})")
        mean, half = t_interval(per_seed.mean(0))
        rows.append(f"| {m} | " + " | ".join(cells) + f" | {mean:.1f} ± {half:.1f}% |")
    return rows


def header(first: str) -> list[str]:
    users = arbitration.EVAL_USERS
    return ["| " + first + " | " + " | ".join(USER_LABELS[u] for u in users) + " | mean |",
            "|---" * (len(users) + 2) + "|"]


def evaluate_state(program, state, seed: int, episodes: int, keep_trace: bool = False):
    """The sound protocol's evaluation of a trained state on the episodes of PRNG seed `seed`."""
    config = program.config
    methods = tuple(m for m in METHODS if m in config.variants or m not in LEARNED)
    return evaluate.run_evaluation(program.arbitration_env(arbitration.EVAL_USERS), state.actor_params,
                                   config.variants, arbitration.EVAL_USERS, methods, config.seeds, episodes,
                                   jax.random.PRNGKey(seed), keep_trace=keep_trace)


def choose(results: dict[str, tuple[float, float]]) -> str:
    """The winner, fixed before any result: the highest validation mean success over the six users
    (combined reward) among the candidates whose collisions stay within 2% for every user, else
    the highest mean. `results`: name -> (mean success, worst user's collision share)."""
    within = {n: r for n, r in results.items() if r[1] <= 0.02} or results
    return max(within, key=lambda n: within[n][0])


def train_sweep(out: pathlib.Path, names: list[str], seed: int, episodes: int, extra: list[str],
                budget_s: float) -> tuple[str, dict[str, tuple[float, float]]]:
    """Trains each candidate (training seed 1) in this process, the programs `python -m
    arbjax.train` runs, and evaluates it on the validation episodes of `seed`; no candidate
    starts after `budget_s` seconds."""
    from arbjax import train

    lines = [f"candidates over `--preset paper --seed 1`, validation seed {seed}, {episodes} episodes per "
             f"seed and user, {jax.devices()[0].device_kind}; success (collisions %)", ""]
    table, results, start = header("candidate: method"), {}, time.time()
    for name in names:
        if time.time() - start > budget_s:
            print(f"{name}: not run (past the {budget_s:.0f} s budget)", flush=True)
            continue
        t0 = time.time()
        config, _ = train.parse_args(["--preset", "paper", "--seed", "1"] + CANDIDATES[name] + extra)
        program = Program(config.validate())
        state = program.init(program.keys(), program.variant_ids)
        for _ in range(config.ddpg.num_episodes // config.chunk):
            state, _ = program.run_chunk(state, program.variant_ids)
        ev = evaluate_state(program, state, seed, episodes)
        rows = summary(ev, ("combined", "env") if table[2:] else ("combined", "env", "blend", "hindsight", "direct"))
        table += [r.replace("| ", f"| {name}: ", 1) for r in rows]
        mi = ev.methods.index("combined")
        results[name] = (float(ev.stats["success"][:, mi].mean()),
                         float(ev.stats["collision"][:, mi].mean((1, 2)).max()))
        print(f"{name} ({' '.join(CANDIDATES[name])}): {time.time() - t0:.1f} s", flush=True)
        print("\n".join(table[-len(rows):]), flush=True)
    return "\n".join(lines + table), results


def run_summary(run: pathlib.Path, eval_dir: str = "eval") -> list[str]:
    """`summary` of a run folder's evaluation (its `episodes_sound.npz`)."""
    from arbjax.report.tables import Evaluation
    from arbjax.run import folder as runs

    config = runs.read_config(run)
    methods = tuple(m for m in METHODS if m in config.variants or m not in LEARNED)
    data = np.load(run / eval_dir / "episodes_sound.npz")
    stats = {k[len("stats_"):]: data[k] for k in data.files}
    ev = Evaluation(arbitration.EVAL_USERS, methods, config.seeds, stats["success"].shape[-1], stats, None)
    return header("method") + summary(ev, ("combined", "env", "direct", "blend", "hindsight"))


def final(out: pathlib.Path, name: str, extra: list[str]) -> str:
    """The winner trained again with the preset's own seed (0) and evaluated on the held-out
    episodes by `python -m arbjax.train`, timed."""
    from arbjax import train

    run, t0 = out / "final", time.time()
    flags = ["--preset", "paper", "--run", str(run), "--overwrite"] + CANDIDATES[name] + extra
    assert train.main(flags) == 0
    wall = time.time() - t0
    lines = [f"final: `python -m arbjax.train {' '.join(flags)}`: {wall:.1f} s train + evaluate on "
             f"{jax.devices()[0].device_kind}", ""] + run_summary(run)
    return "\n".join(lines)


def authority_figure(run: pathlib.Path, out: pathlib.Path, seed: int, episodes: int) -> str:
    """The combined agents' authority w over the episode against Linear blending's alpha and the
    pretraining target's, for the Straight, Noisy 1.0 and Biased users (every seed, `episodes` each):
    means over the steps of each tenth of the episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from arbjax.run import folder as runs

    config = runs.read_config(run)
    program = Program(config)
    state, _, _ = runs.restore_latest(run, program.state_shape())
    arb = program.arbitration_env(arbitration.EVAL_USERS)
    actor = arbitration.actor_for(arb)
    g, horizon = arb.num_goals, arb.env.config.episode_length
    params = jax.tree.map(lambda x: x[:config.seeds], state.actor_params)  # combined: the first variant

    def rollout(p, user, key):
        s = arb.reset_with_user(key, user)

        def body(s, _):
            _, sub, b = authority.split_state(s.obs, g)
            rec = {"w": actor.apply(p, s.obs, authority=True), "alpha": authority.blend_weight(b),
                   "target": authority.target_authority(sub, b, config.pretrain_target, config.lead_angle,
                                                        s.unsteadiness, config.steady_scale),
                   "alive": 1.0 - s.done}
            return env_lib.hold_when_done(s, arb.step(s, actor.apply(p, s.obs))), rec

        return jax.lax.scan(body, s, None, length=horizon)[1]

    users = ("straight", "noisy_1.0", "biased")
    fig, axes = plt.subplots(1, len(users), figsize=(15, 3.6), sharey=True)
    lines = ["| user | curve | " + " | ".join(f"{10 * i}-{10 * i + 10}%" for i in range(10)) + " |",
             "|---" * 12 + "|"]
    for ax, user in zip(axes, users):
        ui = arbitration.EVAL_USERS.index(user)
        keys = jax.vmap(lambda sd: jax.vmap(lambda e: jax.random.fold_in(jax.random.fold_in(
            jax.random.fold_in(jax.random.PRNGKey(seed), ui), sd), e))(jnp.arange(episodes)))(jnp.arange(config.seeds))
        trace = jax.device_get(jax.jit(jax.vmap(jax.vmap(rollout, in_axes=(None, None, 0)), in_axes=(0, None, 0)))(
            params, ui, keys))
        alive = trace["alive"].reshape(-1, horizon)
        steps = alive.sum(-1, keepdims=True)
        phase = np.minimum((10 * np.arange(horizon)[None] / np.maximum(steps, 1)).astype(int), 9)
        for name, colour in (("w", "tab:blue"), ("alpha", "tab:orange"), ("target", "tab:green")):
            v = trace[name].reshape(-1, horizon)
            means = [float((v * alive * (phase == i)).sum() / max((alive * (phase == i)).sum(), 1)) for i in range(10)]
            label = {"w": "learned authority w", "alpha": "Linear blending's alpha",
                     "target": "pretraining target"}[name]
            ax.plot(np.arange(10) * 10 + 5, means, "o-", color=colour, label=label)
            lines.append(f"| {USER_LABELS[user]} | {label} | " + " | ".join(f"{m:.2f}" for m in means) + " |")
        ax.set_title(f"{USER_LABELS[user]} ({config.seeds} seeds x {episodes} episodes)")
        ax.set_xlabel("% of the episode")
        ax.set_ylim(-0.02, 1.02)
    axes[0].set_ylabel("robot's authority")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "authority_beyond.png", dpi=110)
    plt.close(fig)
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("what", choices=("rules", "train", "figure"))
    parser.add_argument("--run", default="runs/beyond", help="figure: the trained run folder")
    parser.add_argument("names", nargs="*", help=f"train: candidates (default all of {tuple(CANDIDATES)})")
    parser.add_argument("--out", default="runs/beyond_sweep")
    parser.add_argument("--seed", type=int, default=777, help="validation episodes' PRNG seed")
    parser.add_argument("--seeds", type=int, default=12)
    parser.add_argument("--memory", type=float, default=0.95, help="rules: the unsteadiness's memory (steady rules)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--train-flags", default="", help="train: flags added to every candidate's (a quick check)")
    parser.add_argument("--budget-s", type=float, default=1e9, help="train: start no candidate after this long")
    parser.add_argument("--prior", action="append", default=[], metavar="NAME:MEAN:COLLISION",
                        help="train: an earlier round's result for `choose` (its final is not run again)")
    parser.add_argument("--final", action="store_true",
                        help="train: then train the winner (`choose`) again with seed 0 and evaluate it held out")
    args = parser.parse_args()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.what == "rules":
        text = rules_sweep(args.seed, args.seeds, args.episodes, args.memory)
    elif args.what == "figure":
        text = authority_figure(pathlib.Path(args.run), out, args.seed, args.episodes)
    else:
        extra = args.train_flags.split()
        text, results = train_sweep(out, args.names or list(CANDIDATES), args.seed, args.episodes, extra,
                                    args.budget_s)
        prior = {p.split(":")[0]: (float(p.split(":")[1]), float(p.split(":")[2])) for p in args.prior}
        if args.final:
            winner = choose({**prior, **results})
            text += f"\n\nwinner: {winner}\n\n"
            text += "(an earlier round's: its final is that round's)" if winner in prior else final(out, winner, extra)
    name = "authority_beyond" if args.what == "figure" else args.what  # the figure's table beside its png
    (out / f"{name}.md").write_text(text + "\n", encoding="utf-8")
    print(text)


if __name__ == "__main__":
    main()
