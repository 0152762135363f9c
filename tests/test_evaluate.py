"""Evaluation: metrics on hand-made trajectories, determinism, tables that parse back."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arbjax import env as env_lib
from arbjax import evaluate, subpolicy
from arbjax.report import tables
from arbjax.task import arbitration, methods


def test_episode_stats_on_a_hand_made_trajectory():
    # A 10 cm x 10 cm square walked in 4 steps (40 cm), then 2 masked steps that must not count.
    pos = jnp.array([[0, 0], [0.1, 0], [0.1, 0.1], [0, 0.1], [0, 0], [0, 0]], jnp.float32)
    nxt = jnp.array([[0.1, 0], [0.1, 0.1], [0, 0.1], [0, 0], [0.5, 0.5], [0.5, 0.5]], jnp.float32)
    trace = {
        "pos": pos, "next_pos": nxt,
        "alive": jnp.array([1, 1, 1, 1, 0, 0], jnp.float32),
        "collision": jnp.array([0, 1, 1, 0, 1, 1], jnp.float32),  # 2 steps in collision while alive
        "boundary": jnp.zeros(6), "multimodal": jnp.array([1, 0, 0, 0, 1, 1], jnp.float32),
    }
    stats = evaluate.episode_stats(trace, jnp.float32(1.0), 0.1)
    assert float(stats["travel_cm"]) == pytest.approx(40.0, abs=1e-3)
    assert float(stats["collision_steps"]) == 2.0 and float(stats["collision"]) == 1.0
    assert float(stats["boundary"]) == 0.0
    assert float(stats["time_to_goal_s"]) == pytest.approx(0.4)
    assert float(stats["decision_fraction"]) == pytest.approx(0.25)
    failed = evaluate.episode_stats(trace, jnp.float32(0.0), 0.1)
    assert np.isnan(float(failed["time_to_goal_s"]))


def test_blend_weight_follows_confidence():
    sub = jnp.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    a_h = jnp.array([0.0, -1.0])

    def vec(scores):
        return jnp.concatenate([a_h, sub.ravel(), jnp.asarray(scores), jnp.zeros(6)])

    # Uniform scores: alpha = 0, pure user. Score 1 on goal 0: alpha = 1, pure a^R_0.
    np.testing.assert_allclose(methods.blend_action(vec([1 / 3, 1 / 3, 1 / 3]), a_h, 3), a_h, atol=1e-6)
    np.testing.assert_allclose(methods.blend_action(vec([1.0, 0.0, 0.0]), a_h, 3), sub[0], atol=1e-6)
    # b_max = 2/3: alpha = (2/3 - 1/3) / (2/3) = 0.5.
    np.testing.assert_allclose(methods.blend_action(vec([2 / 3, 1 / 6, 1 / 6]), a_h, 3),
                               0.5 * sub[0] + 0.5 * a_h, atol=1e-6)


def test_tables_parse_back(tmp_path):
    rows = [{"user": "straight", "method": "direct", "seeds": 2, "success": 0.5, "success_ci95": 0.1234567,
             "time_to_goal_s": None}]
    tables.write_csv(rows, tmp_path / "t.csv")
    back = tables.read_csv(tmp_path / "t.csv")
    assert back[0]["user"] == "straight" and back[0]["seeds"] == 2 and back[0]["time_to_goal_s"] is None
    assert back[0]["success"] == pytest.approx(0.5) and back[0]["success_ci95"] == pytest.approx(0.1234567, rel=1e-5)


@pytest.fixture(scope="module")
def sound_inputs():
    """The arguments of one sound-protocol evaluation (2 variants x 2 seeds, the Straight and
    Noisy 1.0 users, every method, 3 episodes, the Straight user's figure), for the tests below:
    built once, so one evaluation program is compiled for all three and each later test finds it
    already built (`rollouts._EXECUTABLES`)."""
    env = env_lib.BaxterReach()
    arb = arbitration.ArbitrationEnv(env, subpolicy.load(None, env.config), user_names=arbitration.EVAL_USERS)
    actor = arbitration.Actor()
    params = jax.jit(jax.vmap(lambda k: actor.init(k, jnp.zeros(17))))(jax.random.split(jax.random.PRNGKey(0), 4))
    variants, users, key = ("combined", "env"), ("straight", "noisy_1.0"), jax.random.PRNGKey(5)
    return arb, params, variants, users, key


@pytest.mark.slow
def test_evaluation_is_one_deterministic_program(sound_inputs):
    arb, params, variants, users, key = sound_inputs
    args = (arb, params, variants, users, methods.METHODS, 2, 3, key)
    ev1 = evaluate.run_evaluation(*args, figure=("straight", "combined"))
    ev2 = evaluate.run_evaluation(*args, figure=("straight", "combined"))
    for k in ev1.stats:
        np.testing.assert_array_equal(ev1.stats[k], ev2.stats[k])
    assert ev1.stats["success"].shape == (2, len(methods.METHODS), 2, 3)
    # Common random numbers: every method starts from the same scenes.
    start = ev1.trace["pos"][:, :, :, :, 0]
    np.testing.assert_allclose(start, np.broadcast_to(start[:, :1], start.shape))
    # Direct control with the Straight user reaches the goal (straight lines are feasible).
    assert ev1.stats["success"][0, methods.METHODS.index("direct")].mean() == 1.0
    rows = tables.sound_rows(ev1)
    assert len(rows) == 2 * len(methods.METHODS) and all(0 <= r["success"] <= 1 for r in rows)


@pytest.mark.slow
@pytest.mark.parametrize("paper_episodes", [2, 4])
def test_both_protocols_in_one_call_are_each_protocols_own_rollouts(paper_episodes, sound_inputs):
    """`start_protocols` rolls out the sound protocol and the paper protocol in one program: its
    sound results are `run_evaluation`'s, and each method's paper results are that method's
    rollouts of its paper seed from the paper key, here the sound key itself, so they are the
    sound protocol's first episodes of that seed. With more paper episodes than sound ones the
    sound actors' extra rollouts are dropped."""
    from arbjax.run import rollouts

    arb, params, variants, users, key = sound_inputs
    sound_only = evaluate.run_evaluation(arb, params, variants, users, methods.METHODS, 2, 3, key,
                                         figure=("straight", "combined"))
    paper_seeds = [1, 0, 1, 0, 1][:len(methods.METHODS)]
    sound, paper = rollouts.start_protocols(arb, params, variants, users, methods.METHODS, 2, 3, key, paper_episodes,
                                            key, paper_seeds, figure=("straight", "combined"))
    both = sound.result()
    assert both.stats["success"].shape == (2, len(methods.METHODS), 2, 3) and both.trace["pos"].shape[:4] == (
        2, len(methods.METHODS), 2, 3)
    # The same rollouts, vmapped over other batch sizes: equal up to float32 rounding, which the
    # noisy user's 80 steps grow to a few micrometres of position (measured: 5.5e-6 m at most).
    for k in sound_only.stats:
        np.testing.assert_allclose(both.stats[k], sound_only.stats[k], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(both.trace["pos"], sound_only.trace["pos"], atol=1e-4)
    assert both.figure.keys() == sound_only.figure.keys()
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4),
                           {k: v for k, v in both.figure.items() if k not in ("user", "method")},
                           {k: v for k, v in sound_only.figure.items() if k not in ("user", "method")})
    assert len(paper) == len(methods.METHODS)
    common = min(paper_episodes, 3)
    for i, pending in enumerate(paper):
        ev = pending.result()
        assert ev.methods == (methods.METHODS[i],) and ev.trace is None
        assert ev.stats["success"].shape == (2, 1, 1, paper_episodes)
        for k in ev.stats:
            np.testing.assert_allclose(ev.stats[k][:, 0, 0, :common], sound_only.stats[k][:, i, paper_seeds[i], :common],
                                       rtol=1e-4, atol=1e-4)


def test_the_interval_is_students_t_as_scipy_stats_gives_it():
    """`tables.t_interval` (scipy.special's t quantile, without importing scipy.stats) is the
    textbook mean +- t_{0.975, n-1} s / sqrt(n) of scipy.stats, bit for bit; NaNs are dropped."""
    from scipy import stats

    rng = np.random.default_rng(0)
    for n in (2, 3, 5, 12, 30, 100, 1200):
        values = rng.normal(size=n)
        mean, half = tables.t_interval(values)
        assert mean == values.mean()
        assert half == stats.t.ppf(0.975, n - 1) * values.std(ddof=1) / np.sqrt(n)
    mean, half = tables.t_interval(np.array([1.0, np.nan, 3.0]))
    assert mean == 2.0 and half == stats.t.ppf(0.975, 1) * np.std([1.0, 3.0], ddof=1) / np.sqrt(2)
    assert np.isnan(tables.t_interval(np.array([4.0]))[1])


def test_few_seeds_get_a_spread_not_an_interval():
    def rows(seeds):
        r = {"user": "straight", "method": "direct", "seeds": seeds, "episodes_per_seed": 20}
        for name in ("success", "travel_cm", "collision", "boundary", "time_to_goal_s"):
            r.update({name: 0.5, name + "_ci95": 0.3, name + "_sd": 0.02})
        return [r]

    two, twelve = tables.sound_markdown(rows(2)), tables.sound_markdown(rows(12))
    assert "Mean ± sd over 2 seeds" in two and "50.0 ± 2.0%" in two and "± 30.0" not in two
    assert "sd over" not in twelve and "50.0 ± 30.0%" in twelve


def _episode_zero_run(run, config):
    """A run folder at episode 0: `config.json` and a checkpoint of zeros of the program's state."""
    import json

    from arbjax.run import folder as runs
    from arbjax.run.program import Program

    program = Program(config)
    state = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), program.state_shape())
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps(runs.config_to_json(config)))
    runs.save_checkpoint(run, state, 0)
    return program


@pytest.fixture
def stand_in_run(tmp_path, monkeypatch):
    """(run folder at episode 0, its Program) of a small config, whose evaluation rollout is a
    stand-in that returns ones of the real rollout's output shapes (from `jax.eval_shape`,
    nothing of it compiled), so the evaluation's programs compile in a moment; the rest, the
    run's program, checkpoint, arguments, tables and figures, is the command's own."""
    from arbjax.run import exported, rollouts
    from arbjax.run.program import TrainConfig

    config = TrainConfig(seeds=1, chunk=2, eval_episodes=2, pretrain_episodes=2, pretrain_steps=20,
                         ddpg=TrainConfig().ddpg.replace(num_episodes=2, warmup_episodes=1, actor_delay_episodes=1,
                                                         batch_size=16, buffer_size=500)).validate()
    run = tmp_path / "run"
    program = _episode_zero_run(run, config)
    real = rollouts.make_rollout
    shapes = {}

    def stand_in(arb_env, extras=False):
        def rollout(params, method, user, key):
            if arb_env not in shapes:
                shapes[arb_env] = jax.eval_shape(real(arb_env, extras=True), params, method, user, key)
            ones = jax.tree_util.tree_map(lambda s: jnp.ones(s.shape, s.dtype), shapes[arb_env])
            return ones if extras else ones[:2]
        return rollout

    monkeypatch.setattr(rollouts, "make_rollout", stand_in)
    # The stand-in's programs are kept apart from the session's (arbjax.run.exported keys a
    # program by the code's files, which a monkeypatch does not change).
    monkeypatch.setattr(exported, "folder", lambda: tmp_path / "exported")
    return run, program


@pytest.mark.parametrize("ahead", [False, True], ids=["in-evaluate", "compiled-ahead"])
def test_the_evaluation_compiles_a_handful_of_programs(stand_in_run, capsys, ahead):
    """`python -m arbjax.evaluate` compiles each of its programs once: one for both protocols'
    rollouts (with the trajectory figure's episode) and a few small ones. Nothing runs eagerly,
    op by op, where each op is an XLA program of its own. `ahead`: the main job's way, the
    rollouts' program begun in a worker thread from the training program's shapes
    (`evaluation.compile_ahead`) before the evaluation, which then uses it.
    """
    from arbjax import compilation
    from arbjax.run import evaluation

    run, program = stand_in_run
    with compilation.counting_compiles() as compiled:
        if ahead:
            futures = evaluation.compile_ahead(program, paper_episodes=3)
        assert evaluate.main(["--run", str(run), "--paper-episodes", "3", "--no-compile-cache"],
                             program=program if ahead else None) == 0
    out = capsys.readouterr().out
    if ahead:
        assert all(f.done() and f.exception() is None for f in futures)
    assert out.count("compiling the evaluation program") == 1, out
    assert len(compiled) <= 6, compiled  # 4 now: the rollouts, their keys, the protocols' keys, the mixtures
    for name in ("table1_sound.csv", "table1_paper.csv", "authority.png", "trajectories.png", "summary.json"):
        assert (run / "eval" / name).is_file(), name


_SMALL_PROGRAM = """
import jax, jax.numpy as jnp
from arbjax import compilation, vonmises
from arbjax.report import figure_data
compilation.enable_cache()
hits, compiled = [], []
jax.monitoring.register_event_listener(lambda event, **_: hits.append(event) if event.endswith("cache_hits") else None)
jax.monitoring.register_event_duration_secs_listener(
    lambda event, seconds, **_: compiled.append(seconds) if event == "/jax/core/compile/backend_compile_duration" else None)
jax.block_until_ready(figure_data._mixtures(jnp.ones((80, 3, 2)) / 2**0.5, jnp.full((80, 3), 1 / 3),
                                           vonmises.VonMisesConfig()))
print(len(hits), sum(compiled))
"""


def test_the_main_jobs_cache_keeps_the_evaluations_small_programs(tmp_path):
    """The main job's persistent cache (`compilation.enable_cache`) keeps programs that compile in
    `MIN_CACHED_COMPILE_S` or more, so a warm start reads back the evaluation's small ones (the
    figure's mixtures here, 0.2-0.4 s of compile on 2 CPU cores) instead of compiling them again:
    JAX's own threshold, 1 s, left them out. Two fresh processes on one new cache."""
    import os
    import subprocess
    import sys

    from arbjax import compilation

    env = {**os.environ, "ARBJAX_CACHE_DIR": str(tmp_path / "cache")}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    runs = [subprocess.run([sys.executable, "-c", _SMALL_PROGRAM], capture_output=True, text=True, env=env,
                           timeout=300) for _ in range(2)]
    (cold_hits, cold_s), (warm_hits, _) = [tuple(map(float, r.stdout.split())) for r in runs]
    assert cold_hits == 0, runs[0]
    assert compilation.MIN_CACHED_COMPILE_S <= 0.1
    # Read back, unless this machine compiled it in under 0.1 s (then keeping it gains nothing).
    assert warm_hits == 1 or cold_s < 0.1, (runs, cold_s)


def test_the_host_works_while_every_evaluation_program_runs(stand_in_run, monkeypatch):
    """Both protocols' rollouts are dispatched, as one call, before any result is read, and the
    caller's host work (`meanwhile`: the main job's training curves) runs once, in between: the
    device rolls out while the host draws."""
    from arbjax.run import evaluation, rollouts
    from arbjax.run.loading import run_methods

    run, program = stand_in_run
    events = []
    start, result = rollouts.start_protocols, rollouts.PendingEvaluation.result
    monkeypatch.setattr(evaluation, "start_protocols", lambda *a, **k: events.append("start") or start(*a, **k))
    monkeypatch.setattr(rollouts.PendingEvaluation, "result", lambda self: events.append("result") or result(self))
    assert evaluate.main(["--run", str(run), "--paper-episodes", "3", "--no-compile-cache"], program=program,
                         meanwhile=lambda: events.append("meanwhile")) == 0
    results = 1 + len(run_methods(program.config))  # the sound protocol's, then the paper protocol's per method
    assert events == ["start", "meanwhile"] + ["result"] * results, events
    assert (run / "eval" / "table1_paper.csv").is_file()


def test_the_run_just_trained_is_evaluated_without_reading_its_checkpoint_back(stand_in_run, tmp_path, monkeypatch):
    """`evaluate.main(trained=)`, the main job's way: the `Run` the training has just returned is
    evaluated from its actors in memory where its checkpoint is the folder's newest (the bits
    that checkpoint holds), and the folder's newest checkpoint is read back where it is not."""
    import dataclasses

    from arbjax.run import loading

    run, program = stand_in_run
    trained = loading.load_run(run)
    read, evaluated = [], []
    real_load, real_evaluate = loading.load_run, evaluate.evaluate
    monkeypatch.setattr(loading, "load_run", lambda *a, **k: read.append(a) or real_load(*a, **k))
    monkeypatch.setattr(evaluate, "evaluate", lambda r, *a, **k: evaluated.append(r) or real_evaluate(r, *a, **k))

    def main(out, given):
        return evaluate.main(["--run", str(run), "--paper-episodes", "3", "--no-compile-cache", "--out", str(out)],
                             program=program, trained=given)

    assert main(tmp_path / "eval_trained", trained) == 0
    assert read == [] and evaluated[-1].actor_params is trained.actor_params
    stale = [dataclasses.replace(trained, episodes=trained.episodes + 2),  # a newer checkpoint than it
             dataclasses.replace(trained, checkpoint=None),
             dataclasses.replace(trained, path=tmp_path / "elsewhere"),
             dataclasses.replace(trained, config=trained.config.replace(seed=trained.config.seed + 1))]
    for i, given in enumerate(stale):
        assert main(tmp_path / f"eval_{i}", given) == 0
        assert len(read) == i + 1 and evaluated[-1].actor_params is not given.actor_params, given
    # That the training's own `Run` is its newest checkpoint, with its bits, is
    # tests/test_train.py's (this stand-in's tables do not depend on the actors).


def test_a_kept_program_is_the_jitted_one_without_a_trace(tmp_path, monkeypatch):
    """`run.exported.compile_exported`: the first compile exports the program, the next reads it
    back instead of tracing the function again (it is not called), and both give the jitted
    program's outputs bitwise, arbjax's own pytree nodes (an `env.Scene`) included."""
    from arbjax.run import exported

    monkeypatch.setattr(exported, "folder", lambda: tmp_path)
    assert exported.usable()  # the test session's compilation cache is on (conftest.py)
    traced = []

    def program(x, key):
        traced.append(1)
        noise = jax.random.normal(key, x.shape)
        return {"scene": env_lib.Scene(goal_pos=x * 2, obstacle_pos=x[0], obstacle_radius=jnp.sum(noise),
                                       start_pos=jnp.sin(x[1]) + noise[0])}, jnp.cumsum(x)

    args = (np.linspace(0, 1, 6, dtype=np.float32).reshape(3, 2), np.asarray([0, 7], np.uint32))
    want = jax.jit(program)(*args)
    outs = []
    for _ in range(2):
        call = exported.compile_exported("probe program", jax.jit(program), args, key=("probe", 1))
        outs.append(call(*args))
    assert len(traced) == 2  # the jit above and the export; the second compile read the file
    assert len(list(tmp_path.glob("probe-program-*.bin"))) == 1
    for got in outs:
        assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
        for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
            np.testing.assert_array_equal(a, b)
    # Another key is another program.
    exported.compile_exported("probe program", jax.jit(program), args, key=("probe", 2))
    assert len(traced) == 3


def _another(field, value):
    """A value of a `TrainConfig` field other than `value` (for the key test below)."""
    choices = field.metadata.get("choices") or field.metadata.get("names")
    if field.metadata.get("names") is not None:
        return tuple(value[:1]) if len(value) > 1 else tuple(choices[:2])
    if choices is not None:
        return next(c for c in choices if c != value)
    if isinstance(value, bool) or value is None:
        return None if value is not None else "elsewhere"
    if isinstance(value, (int, float)):
        return type(value)(value * 0.5 + 0.25) if isinstance(value, float) else value + 1
    return value


def _options(task):
    return {k: repr(v) for k, v in vars(task).items() if not k.startswith("_") and k != "subpolicy"}


def test_a_kept_evaluation_program_is_keyed_by_every_option_of_its_task(env, policy):
    """`exported.env_key`: a program kept for one task is never read back for a task that differs
    in any option, whichever field of the config set it (a beyond run's residual bound, lead angle
    or unsteadiness memory included), or a new one."""
    import dataclasses

    from arbjax.run import exported, program

    base = program.PRESETS["beyond"]
    task = program.make_task(base, env, policy, arbitration.EVAL_USERS)
    key = exported.env_key(task)
    assert exported.env_key(program.make_task(base, env, policy, arbitration.EVAL_USERS)) == key
    changed = 0
    for field in dataclasses.fields(base):
        if field.name in ("subpolicy", "scene", "preset", "ddpg"):  # another file, scene or DDPG
            continue
        other = base.replace(**{field.name: _another(field, getattr(base, field.name))})
        if other == base:
            continue
        other_task = program.make_task(other, env, policy, arbitration.EVAL_USERS)
        if _options(other_task) != _options(task):  # (the scene's options key it through its env's config)
            changed += 1
            assert exported.env_key(other_task) != key, field.name
    assert changed >= 12  # the task's own options, not only the training's


def test_the_trace_sizes_the_memory_check_uses_are_the_rollouts(env, policy):
    """`memory.TRACE_BYTES_PER_STEP` and `STATS_BYTES_PER_EPISODE` cover the rollout's
    outputs (by `jax.eval_shape`), for the paper's task and the beyond preset's, within 10%."""
    from arbjax.run import memory, program, rollouts

    for preset in ("paper", "beyond"):
        task = program.make_task(program.PRESETS[preset], env, policy, arbitration.EVAL_USERS)
        actor = task.actor()
        params = jax.eval_shape(lambda k: actor.init(k, jnp.zeros(task.observation_size)), jax.random.PRNGKey(0))
        stats, trace = jax.eval_shape(rollouts.make_rollout(task), params, jnp.int32(0), jnp.int32(0),
                                      jax.random.PRNGKey(0))
        size = lambda tree: sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(tree))  # noqa: E731
        per_step = size(trace) / env.config.episode_length
        assert per_step <= memory.TRACE_BYTES_PER_STEP <= 1.1 * per_step, (preset, per_step)
        assert size(stats) <= memory.STATS_BYTES_PER_EPISODE <= 1.1 * size(stats), (preset, size(stats))


def test_episodes_past_the_machines_memory_are_refused_before_any_work(tmp_path, capsys):
    """evaluate --episodes (or --paper-episodes) and train's --eval-episodes: one error line
    naming the flag and the memory, exit 2, before the run is loaded or anything trained (train
    makes no folder)."""
    from arbjax import train
    from arbjax.run.program import TrainConfig

    run = tmp_path / "run"
    _episode_zero_run(run, TrainConfig(seeds=1, chunk=2, ddpg=TrainConfig().ddpg.replace(
        num_episodes=2, warmup_episodes=1, actor_delay_episodes=1)).validate())
    assert evaluate.main(["--run", str(run), "--episodes", str(10**8)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --episodes=100000000: the evaluation's per-step traces need about "), err
    assert not (run / "eval").exists()
    # The paper protocol's episodes, where they are the more, are the flag named.
    assert evaluate.main(["--run", str(run), "--episodes", "2", "--paper-episodes", str(10**8)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --paper-episodes=100000000: the evaluation's per-step"), err
    assert train.main(["--eval-episodes", str(10**8), "--run", str(tmp_path / "new")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --eval-episodes=100000000: the evaluation's"), err
    assert not (tmp_path / "new").exists()
