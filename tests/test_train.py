"""`python -m arbjax.train`: option checking, exact resume, and a run that learns."""

import concurrent.futures
import contextlib
import io
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest
from tiny import TINY  # the runs below (tests/tiny.py)

import arbjax
from arbjax import diagnostics, evaluate, train
from arbjax.run import folder as runs
from arbjax.teleop import __main__ as teleop_cli

pytestmark = pytest.mark.slow  # whole training runs, planning or servers: `-m "not slow"` skips them


SHARDED = ("--cpu-devices", "XLA_FLAGS")  # the two ways test_cpu_devices_shard_the_main_job splits the CPU


def _sharded_main_job(run, how):
    """TINY in a fresh process on 2 CPU devices (`--cpu-devices 2`, or XLA_FLAGS' forced count),
    `--devices 2` sharding the agents over both."""
    argv = [sys.executable, "-m", "arbjax.train", *TINY, "--run", str(run), "--devices", "2"]
    env = dict(os.environ)
    # The test session's compilation cache (conftest.py), for the two variants to share what they can.
    env.update(JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.2", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    if how == "XLA_FLAGS":
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    else:
        argv += ["--cpu-devices", "2"]
    return subprocess.run(argv, capture_output=True, text=True, timeout=600, env=env)


@pytest.fixture(scope="module", autouse=True)
def sharded_runs(request, tmp_path_factory):
    """The sharded runs test_cpu_devices_shard_the_main_job checks: {how: (run folder, future of
    the finished process)}, only those of the selected tests.

    They start with the module's first test, in a background thread, one after the other (the
    second loads the first one's programs from the compilation cache), so that their compiles
    overlap this process's runs below, which leave one of the 2 cores mostly idle. The module
    ends when they have.
    """
    selected = {item.name for item in request.session.items if item.module is request.module}
    wanted = [how for how in SHARDED if f"test_cpu_devices_shard_the_main_job[{how}]" in selected]
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
        runs = {}
        for how in wanted:
            run = tmp_path_factory.mktemp("sharded") / "r"
            runs[how] = run, pool.submit(_sharded_main_job, run, how)
        yield runs


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--episodes", "-3"], "--episodes=-3"),
        (["--chunk", "7"], "--chunk=7"),
        (["--variants", "combined,bogus"], "--variants=combined,bogus"),
        (["--gamma", "1.5"], "gamma=1.5"),
        (["--warmup-episodes", "500"], "--warmup-episodes=500"),
        (["--scene", "moon"], "--scene='moon'"),
        (["--episode-end", "never"], "--episode-end='never'"),
        (["--intent-evidence", "gaze"], "--intent-evidence='gaze'"),
        (["--intent-beta", "-1"], "--intent-beta=-1.0"),
        (["--user-set", "robots"], "--user-set='robots'"),
        (["--peak-threshold", "1.5"], "--peak-threshold=1.5"),
        (["--wrong-object-reward", "nan"], "--wrong-object-reward=nan"),
        (["--train-users", "noisy_1.0,robot"], "--train-users=noisy_1.0,robot: choose from"),
        (["--train-users", "biased,biased"], "--train-users=biased,biased: names a user twice"),
        (["--seed", str(10**23)], f"--seed={10**23}: must be an integer in"),
        (["--stop-after", "-1"], "--stop-after=-1: must be an integer >= 1"),  # no run folder without a checkpoint
        (["--checkpoint-interval", "-5"], "--checkpoint-interval=-5.0: must be a finite number >= 0"),
        (["--checkpoint-interval", "inf"], "--checkpoint-interval=inf: must be a finite number >= 0"),
        (["--seeds", str(2**40)], f"--seeds={2**40}: must be an integer in [1, 2147483647]"),
        (["--pretrain-episodes", "30000000"], "--pretrain-episodes=30000000: x 80 steps is 2400000000 states"),
        (["--collision-reward", "-inf"], "--collision-reward=-inf: must be a finite number"),
    ],
)
def test_bad_options_are_rejected_before_compiling(argv, message, tmp_path, capsys):
    assert train.main(argv + ["--run", str(tmp_path / "r")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # rejected before anything was written


def test_existing_run_is_not_overwritten_silently(tmp_path, capsys):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "keep.txt").write_text("x")
    assert train.main(TINY + ["--run", str(tmp_path / "r")]) == 2
    assert "exists" in capsys.readouterr().err
    assert (tmp_path / "r" / "keep.txt").exists()


def test_overwrite_and_resume_touch_only_runs_and_check_first(stopped_run, tmp_path, capsys):
    """--overwrite replaces only a run folder, and only once the new run can start; --resume
    needs a run folder."""
    other = tmp_path / "notes"
    other.mkdir()
    (other / "readme.txt").write_text("mine")
    for flag in ("--overwrite", "--resume"):
        assert train.main(TINY + ["--run", str(other), flag]) == 2
        assert "not a run folder" in capsys.readouterr().err
    assert (other / "readme.txt").read_text() == "mine" and len(list(other.iterdir())) == 1
    assert train.main(TINY + ["--run", str(tmp_path / "nowhere"), "--resume"]) == 2
    assert "does not exist" in capsys.readouterr().err and not (tmp_path / "nowhere").exists()
    run = tmp_path / "run"
    shutil.copytree(stopped_run, run)
    before = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()}
    assert train.main(TINY + ["--run", str(run), "--overwrite", "--subpolicy", str(tmp_path / "missing")]) == 2
    assert "--subpolicy" in capsys.readouterr().err
    after = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()}
    assert after == before and not (tmp_path / "run.replaced").exists()


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """An uninterrupted run of TINY (read-only for the tests)."""
    run = tmp_path_factory.mktemp("short") / "full"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert train.main(TINY + ["--run", str(run)]) == 0
    (run / "stdout.txt").write_text(out.getvalue())
    return run


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory):
    """TINY stopped after its first chunk, with its checkpoint (tests resume or damage a copy)."""
    run = tmp_path_factory.mktemp("stopped") / "split"
    assert train.main(TINY + ["--run", str(run), "--stop-after", "2"]) == 0
    return run


def test_a_run_folder_of_version_1_reads_as_the_earlier_task():
    v3 = json.loads((pathlib.Path(__file__).parent / "config_v3.json").read_text())
    old = {"version": 1, **{k: v for k, v in v3.items()
                             if k not in ("version", "scene", "episode_end", "intent_beta", "intent_evidence", "user_set")}}
    config = runs.config_from_json(old)
    assert (config.scene, config.episode_end, config.intent_beta, config.intent_evidence, config.user_set) == (
        "tall", "true_goal", 250.0, "path", "legacy")
    assert runs.config_from_json(runs.config_to_json(arbjax.TrainConfig())) == arbjax.TrainConfig()


@pytest.mark.parametrize("workers", [1, 2])
def test_what_follows_the_training_compiles_after_the_set_up_where_cores_are_few(tmp_path, monkeypatch, workers):
    """`train(ahead=)` begins the programs that follow the training (the main job's evaluation)
    beside the set-up's and the chunk's compiles where `compilation.workers()` allows a third
    compile, and else once the set-up is compiled, so that on two cores the two compiles the
    training waits for have the cores to themselves."""
    from arbjax import compilation
    from arbjax.run import training

    events = []
    compiled = training.compiled_program

    def logged(program, label, *args, **kwargs):
        out = compiled(program, label, *args, **kwargs)
        if label.startswith("set-up"):
            events.append("set-up compiled")
        return out

    monkeypatch.setattr(compilation, "workers", lambda: workers)
    monkeypatch.setattr(training, "compiled_program", logged)
    config, _ = train.parse_args(TINY)
    training.train(config, tmp_path / "run", progress=False, stop_after=2, ahead=lambda program: events.append("ahead"))
    assert events == (["ahead", "set-up compiled"] if workers > 1 else ["set-up compiled", "ahead"]), events


def test_main_job_says_what_it_compiles(short_run):
    out = (short_run / "stdout.txt").read_text()
    for program in ("set-up program (pretraining, replay buffers)", "training program (2 episodes a call)"):
        assert f"compiling the {program} ... done in" in out, out


def test_a_second_run_in_one_process_uses_the_programs_compiled_for_the_first(stopped_run, tmp_path, capsys):
    """A run from Python with a config this process has compiled before (`stopped_run`'s) takes
    its programs from memory (`arbjax.run.exported._KEPT`): nothing compiled or read back from
    the cache, the same metrics."""
    from arbjax import compilation
    from arbjax.run import exported

    assert train.main(TINY + ["--run", str(tmp_path / "first"), "--stop-after", "2"]) == 0
    capsys.readouterr()
    with compilation.counting_compiles() as compiled:
        assert train.main(TINY + ["--run", str(tmp_path / "again"), "--stop-after", "2"]) == 0
    out = capsys.readouterr().out
    for program in ("set-up program (pretraining, replay buffers)", "training program (2 episodes a call)"):
        assert f"compiling the {program} ... done in 0.0 s (compiled before in this process)" in out, out
    assert "jit_call" not in compiled, compiled
    assert runs.read_metrics(tmp_path / "again") == runs.read_metrics(stopped_run)
    # Forgotten (a benchmark's warm row), they are read back from the persistent cache instead.
    exported.forget()
    assert train.main(TINY + ["--run", str(tmp_path / "read"), "--stop-after", "2"]) == 0
    assert capsys.readouterr().out.count("(from the cache)") == 2


def test_a_warm_start_reads_the_state_shapes_from_the_kept_set_up_program(stopped_run, monkeypatch):
    """Where the set-up program is kept (`stopped_run` exported it), the training state's shapes,
    which the training program compiles for, are its outputs read back: nothing traced, and the
    same shapes and dtypes as the trace of `Program.state_shape`."""
    from arbjax.run import training
    from arbjax.run.program import Program

    config, _ = train.parse_args(TINY)
    traced = Program(config).state_shape()
    calls = []
    eval_shape = jax.eval_shape
    monkeypatch.setattr(jax, "eval_shape", lambda *a, **k: calls.append(a[0]) or eval_shape(*a, **k))
    read = training.state_shape(Program(config))
    assert calls == [], calls
    assert jax.tree.structure(read) == jax.tree.structure(traced)
    assert [(x.shape, x.dtype) for x in jax.tree.leaves(read)] == [(x.shape, x.dtype) for x in jax.tree.leaves(traced)]
    # Without a kept set-up program (another config), the shapes are traced as before.
    other = Program(config.replace(seed=config.seed + 1))
    assert training.state_shape(other) is not None and calls


def test_the_curves_are_drawn_even_where_the_evaluation_stops_first(stopped_run, tmp_path, monkeypatch, capsys):
    """The main job draws its training curves while the evaluation's programs run; an evaluation
    that stops before it dispatches them still leaves the curves."""
    from arbjax.errors import UsageError
    from arbjax.run import evaluation

    def refuse(*args, **kwargs):
        raise UsageError("the evaluation stops here")

    monkeypatch.setattr(evaluation, "compile_ahead", lambda *args, **kwargs: [])  # nothing compiled for it
    monkeypatch.setattr(evaluate, "evaluate", refuse)
    run = tmp_path / "run"
    shutil.copytree(stopped_run, run)
    assert train.main([a for a in TINY if a != "--no-eval"] + ["--run", str(run), "--resume"]) == 2
    assert "the evaluation stops here" in capsys.readouterr().err
    assert (run / "training_curves.png").is_file() and (run / "training_curves.csv").is_file()


def test_resumed_run_ends_with_the_same_metrics(short_run, stopped_run, tmp_path):
    full, split = short_run, tmp_path / "split"
    shutil.copytree(stopped_run, split)
    assert len(runs.read_metrics(split)) == 2 * 2  # 2 episodes x 1 seed x 2 variants
    assert train.main(TINY + ["--run", str(split), "--resume"]) == 0
    a, b = runs.read_metrics(full), runs.read_metrics(split)
    assert len(a) == len(b) == 4 * 2
    for ra, rb in zip(a, b):
        assert ra == rb
    assert (full / "training_curves.png").exists() and (full / "training_curves.csv").exists()
    # Resuming with other options is refused.
    assert train.main(TINY + ["--run", str(split), "--resume", "--gamma", "0.5"]) == 2


def test_each_chunk_starts_before_the_last_ones_checkpoint_is_written(short_run, tmp_path, monkeypatch):
    """The training loop dispatches chunk k + 1 before it writes chunk k's metrics and
    checkpoint (the devices train while the host writes), and the run is the uninterrupted one's;
    with `--checkpoint-interval 0` every chunk's state is written, with the default (30 s) only the
    last one of this short run."""
    from arbjax.run import training

    events = []
    compiled = training.compiled_program

    def recording_program(program, label, *args, **kw):
        call = compiled(program, label, *args, **kw)
        return (lambda *a: (events.append("chunk"), call(*a))[1]) if label.startswith("training") else call

    save = runs.save_checkpoint
    monkeypatch.setattr(training, "compiled_program", recording_program)
    monkeypatch.setattr(runs, "save_checkpoint", lambda run, state, done: (events.append(f"save {done}"),
                                                                              save(run, state, done))[1])
    run = tmp_path / "r"
    with contextlib.redirect_stdout(io.StringIO()):
        assert train.main(TINY + ["--run", str(run), "--checkpoint-interval", "0"]) == 0
    assert events == ["chunk", "chunk", "save 2", "save 4"]
    assert runs.read_metrics(run) == runs.read_metrics(short_run)
    assert [n for _, n in runs.checkpoints(run)] == [2, 4]
    events.clear()
    with contextlib.redirect_stdout(io.StringIO()):
        assert train.main(TINY + ["--run", str(tmp_path / "default")]) == 0
    assert events == ["chunk", "chunk", "save 4"]
    assert runs.read_metrics(tmp_path / "default") == runs.read_metrics(short_run)
    assert [n for _, n in runs.checkpoints(tmp_path / "default")] == [4]


def test_the_returned_run_is_the_newest_checkpoint_and_meanwhile_follows_the_first_dispatch(
        short_run, tmp_path, monkeypatch):
    """`training.train` returns the `Run` that `evaluate.main(trained=)` takes as its folder's
    newest checkpoint, so the main job's evaluation reads nothing back, with that checkpoint's
    actors bit for bit; and `train(meanwhile=)` is called once, right after the first chunk is
    dispatched (the main job's plotting import on an accelerator)."""
    from arbjax.run import loading, training

    events = []
    compiled = training.compiled_program

    def recording_program(program, label, *args, **kw):
        call = compiled(program, label, *args, **kw)
        return (lambda *a: (events.append("chunk"), call(*a))[1]) if label.startswith("training") else call

    monkeypatch.setattr(training, "compiled_program", recording_program)
    config, _ = train.parse_args(TINY + ["--run", str(tmp_path / "r")])
    with contextlib.redirect_stdout(io.StringIO()):
        run = training.train(config, tmp_path / "r", progress=False, meanwhile=lambda: events.append("meanwhile"))
    assert events == ["chunk", "meanwhile", "chunk"]
    assert runs.read_metrics(run.path) == runs.read_metrics(short_run)
    found = runs.checkpoints(run.path)
    assert evaluate._is_newest(run, run.path, runs.read_config(run.path), found)
    read = loading.load_run(run.path).actor_params
    for got, want in zip(jax.tree_util.tree_leaves(run.actor_params), jax.tree_util.tree_leaves(read)):
        assert np.asarray(got).tobytes() == np.asarray(want).tobytes()


def test_a_diverged_training_stops_in_one_line_and_checkpoints_nothing_of_it(tmp_path, capsys, monkeypatch):
    """Losses that are not finite (here made NaN in the chunk's metrics, as learning rates of
    1e30 make them) stop the training: exit 2, one line naming the learning rates, the episode,
    the variant and the seed; the metrics stay, no checkpoint of the diverged state is written."""
    from arbjax import sharding

    real = sharding.unshard

    def nan_critic_loss(tree):
        out = real(tree)
        if isinstance(out, dict) and "critic_loss" in out:
            loss = np.asarray(out["critic_loss"]).copy()
            loss[1, 1] = np.nan  # the env variant's seed 0, the chunk's second episode
            out = {**out, "critic_loss": loss}
        return out

    monkeypatch.setattr(sharding, "unshard", nan_critic_loss)
    run = tmp_path / "run"
    capsys.readouterr()
    assert train.main(TINY + ["--run", str(run)]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error")]
    assert err == ["error: --actor-lr=0.001, --critic-lr=0.001: the training diverged: critic_loss=nan at episode 2 "
                   "(env, seed 0); what the run wrote before it stays (smaller learning rates or --tau, or rewards "
                   "of a smaller scale, may train)"], err
    assert runs.checkpoints(run) == [] and len(runs.read_metrics(run)) == 2 * 2  # the chunk's rows, for its record


def test_actors_that_are_not_finite_after_finite_losses_are_a_divergence_too():
    """The chunk's last update can make the actors NaN while the losses it reported (computed
    before it) are finite: the actors are checked too, before their state is checkpointed."""
    from arbjax.errors import UsageError
    from arbjax.run import training

    config = arbjax.PRESETS["cpu"]  # 2 seeds x 2 variants, chunks of 10 episodes
    metrics = {"critic_loss": np.zeros((4, 10)), "actor_loss": np.zeros((4, 10))}
    actors = {"w": np.zeros((4, 3)), "b": np.zeros((4,))}
    training.check_finite(config, metrics, 20, actors)
    actors["b"][3] = np.inf
    with pytest.raises(UsageError, match=r"diverged: its actor is not finite after episode 30 \(env, seed 1\)"):
        training.check_finite(config, metrics, 20, actors)
    metrics["actor_loss"][2, 4] = np.nan  # a loss is named first, with its episode
    with pytest.raises(UsageError, match=r"diverged: actor_loss=nan at episode 25 \(env, seed 0\)"):
        training.check_finite(config, metrics, 20, actors)


def test_an_actor_that_is_not_finite_is_refused_by_what_loads_it(stopped_run, tmp_path, capsys):
    from arbjax.errors import UsageError
    from arbjax.run import loading
    from arbjax.run.program import Program

    run = tmp_path / "run"
    shutil.copytree(stopped_run, run)
    config = runs.read_config(run)
    state, done, _ = runs.restore_latest(run, Program(config).state_shape())
    nan = jax.tree.map(lambda x: np.full(x.shape, np.nan, x.dtype), state.actor_params)
    newest = runs.save_checkpoint(run, state.replace(actor_params=nan), done + 2)
    with pytest.raises(UsageError, match=f"^{newest}: the actors' parameters are not finite"):
        loading.load_run(run)
    assert evaluate.main(["--run", str(run), "--episodes", "2"]) == 2
    assert "the actors' parameters are not finite" in capsys.readouterr().err


def test_a_resume_without_a_checkpoint_says_it_starts_again(stopped_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(stopped_run, run)
    shutil.rmtree(run / "checkpoints")
    (run / "checkpoints").write_text("not a folder")
    assert train.main(TINY + ["--run", str(run), "--resume"]) == 2
    assert "checkpoints is a file, not the run's checkpoint folder" in capsys.readouterr().err
    (run / "checkpoints").unlink()
    assert train.main(TINY + ["--run", str(run), "--resume", "--stop-after", "2"]) == 0
    assert f"resumed {run}: it has no checkpoint yet, so it starts again at episode 0" in capsys.readouterr().out


def test_corrupt_checkpoint_is_detected(stopped_run, tmp_path):
    run = tmp_path / "r"
    shutil.copytree(stopped_run, run)
    ckpt, _ = runs.latest_checkpoint(run)
    for f in ckpt.rglob("*"):
        if f.is_file() and f.stat().st_size > 64 and f.name != "DONE":
            f.write_bytes(b"\0" * f.stat().st_size)
    config = runs.config_from_json(json.loads((run / "config.json").read_text()))
    program = train.Program(config)
    with pytest.raises(ValueError, match="checkpoint"):
        runs.load_checkpoint(ckpt, program.state_shape())
    # What was written before is still there.
    assert len(runs.read_metrics(run)) == 2 * 2


def test_metrics_rows_name_episode_seed_and_variant(short_run):
    rows = runs.read_metrics(short_run)
    assert len(rows) == 4 * 1 * 2
    assert {(r["episode"], r["seed"], r["variant"]) for r in rows} == {
        (e, s, v) for e in range(1, 5) for s in (0,) for v in ("combined", "env")}
    assert all(np.isfinite(r["episode_return"]) for r in rows)


def test_cpu_preset_learns_with_the_combined_reward(tmp_path):
    """The main job's training (cpu preset, --no-eval): the combined reward hands authority to
    the human, and success stays high.

    The pretrained agents start at full robot authority, which is already good in this task
    (success 0.90 over episodes 1-20), so learning shows in the authority: measured (2-core
    CPU, jax 0.10.2), the combined agents' mean per-step distance |a^S - a^H| fell from 0.424
    (episodes 1-20) to 0.311 (61-100), the environment-reward agents' from 0.456 to 0.433;
    combined success over 61-100 was 0.925.
    """
    run = tmp_path / "cpu"
    assert train.main(["--run", str(run), "--no-eval"]) == 0
    rows = runs.read_metrics(run)

    def mean(key, variant, lo, hi):
        sel = [r for r in rows if r["variant"] == variant and lo <= r["episode"] <= hi]
        return np.mean([r[key] / (r["episode_length"] if key.startswith("env/dist") else 1) for r in sel])

    first, last = mean("env/dist_to_human", "combined", 1, 20), mean("env/dist_to_human", "combined", 61, 100)
    assert last <= first - 0.05, (first, last)
    env_drop = mean("env/dist_to_human", "env", 1, 20) - mean("env/dist_to_human", "env", 61, 100)
    assert first - last > env_drop, (first - last, env_drop)
    assert mean("env/goal_reached", "combined", 61, 100) >= 0.8


def test_plotting_is_imported_beside_the_training_on_an_accelerator_only(monkeypatch):
    """`train.prefetch_plotting`: on an accelerator, whose host waits while the training runs,
    matplotlib and the scene drawing are imported in a worker thread, and an import that fails
    there is left for the drawing's own import to report; on the CPU nothing is begun."""
    import importlib
    import threading

    imported = []
    monkeypatch.setattr(importlib, "import_module", lambda name: imported.append(name))
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    assert train.prefetch_plotting() is None and imported == []
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    thread = train.prefetch_plotting()
    thread.join(10)
    assert imported == ["arbjax.report.plotting"] and thread.daemon

    def broken(name):
        raise ImportError("no matplotlib here")

    raised = []
    monkeypatch.setattr(importlib, "import_module", broken)
    monkeypatch.setattr(threading, "excepthook", lambda args: raised.append(args.exc_value))
    train.prefetch_plotting().join(10)
    assert raised == []


def test_cpu_devices_option():
    assert train.cpu_device_count(None) == 1
    assert train.cpu_device_count(3) == 3
    assert train.cpu_device_count(0) >= 1
    for bad in (-1, True):
        with pytest.raises(ValueError, match="--cpu-devices"):
            train.cpu_device_count(bad)
    # JAX already runs in this process: asking for a count it lacks is a clear error, not a crash.
    have = len(jax.devices("cpu"))
    train.set_cpu_devices(have, explicit=True)
    train.set_cpu_devices(have + 1, explicit=False)
    with pytest.raises(ValueError, match="already started"):
        train.set_cpu_devices(have + 1, explicit=True)
    assert train.main(["--cpu-devices", "-2"]) == 2


@pytest.mark.parametrize("how", SHARDED)
def test_cpu_devices_shard_the_main_job(sharded_runs, how):
    """In a fresh process, `--cpu-devices 2` or XLA_FLAGS' forced count split the CPU and
    `--devices 2` shards the agents over both devices."""
    run, job = sharded_runs[how]
    proc = job.result()
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "2 agents on 2 cpu device(s)" in proc.stdout, proc.stdout[-2000:]
    rows = runs.read_metrics(run)
    assert len(rows) == 4 * 2 and all(np.isfinite(r["episode_return"]) for r in rows)


# ------------------------------------------------------------------ faults
def _snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


# A config.json value of the wrong type, as a user's edit might leave it: (key, value).
WRONG_TYPES = {"config-seeds-text": ("seeds", "twelve"), "config-eval-episodes-text": ("eval_episodes", "x"),
               "config-actor-lr-text": ("ddpg.actor_lr", "NaN")}
# Values of the right type that no run has: past the programs' int32 counts, or not its checkpoint's.
WRONG_SIZES = {"config-seeds-huge": ("seeds", 10**24), "config-seeds-not-the-checkpoints": ("seeds", 2**30)}


def _damage(run, what):
    """Damages a copy of a stopped run as a user or a disk might."""
    if what in WRONG_TYPES or what in WRONG_SIZES:
        key, value = {**WRONG_TYPES, **WRONG_SIZES}[what]
        data = json.loads((run / "config.json").read_text())
        (data["ddpg"] if key.startswith("ddpg.") else data)[key.removeprefix("ddpg.")] = value
        (run / "config.json").write_text(json.dumps(data))
    elif what == "unmarked-config-truncated":  # a folder arbjax did not mark, its config.json no run's
        (run / ".arbjax-output").unlink()
        (run / "config.json").write_text((run / "config.json").read_text()[:40])
    elif what == "marked-by-dataset":  # a folder another command of arbjax's wrote
        (run / ".arbjax-output").write_text(json.dumps({"written_by": "arbjax.rrt_dataset"}))
    elif what == "unmarked-with-users-file":  # a run without the marker, and a file of the user's in it
        (run / ".arbjax-output").unlink()
        (run / "thesis.tex").write_text("mine")
    elif what == "marked-with-users-file":  # a run of arbjax.train's, and a file of the user's beside it
        (run / "thesis.tex").write_text("mine")
    elif what == "marked-with-recordings":  # the teleop page's recordings in their default folder
        (run / "teleop").mkdir()
        (run / "teleop" / ".arbjax-output").write_text(json.dumps({"written_by": "arbjax.teleop"}))
        (run / "teleop" / "episode_0001.npz").write_bytes(b"a person's episode")
    elif what == "users-file-in-eval":  # the run's evaluation folder, and a file of the user's in it
        (run / "eval").mkdir(exist_ok=True)
        (run / "eval" / ".arbjax-output").write_text(json.dumps({"written_by": "arbjax.evaluate"}))
        (run / "eval" / "summary.json").write_text("{}")
        (run / "eval" / "notes.txt").write_text("mine")
    elif what == "user-folder-in-out":
        (run / "mine").mkdir()
        (run / "mine" / "thesis.tex").write_text("mine")
    elif what == "config-truncated":
        (run / "config.json").write_text((run / "config.json").read_text()[:40])
    elif what == "config-nested-deeply":  # deeper than Python's recursion
        (run / "config.json").write_text('{"seeds": ' + "[" * 100_000 + "]" * 100_000 + "}")
    elif what == "config-int-of-5000-digits":  # more digits than Python converts
        (run / "config.json").write_text('{"version": 4, "seeds": ' + "9" * 5000 + "}")
    elif what == "metrics-episode-a-string":
        lines = (run / "metrics.jsonl").read_text().splitlines(keepends=True)
        row = json.loads(lines[3])
        (run / "metrics.jsonl").write_text("".join(lines[:3] + [json.dumps(row | {"episode": "1"}) + "\n"] + lines[4:]))
    elif what == "metrics-nested-deeply":
        lines = (run / "metrics.jsonl").read_text().splitlines(keepends=True)
        (run / "metrics.jsonl").write_text("".join(lines[:3] + ["[" * 100_000 + "\n"] + lines[3:]))
    elif what == "config-empty":
        (run / "config.json").write_text("")
    elif what == "config-unknown-key":
        data = json.loads((run / "config.json").read_text())
        (run / "config.json").write_text(json.dumps({**data, "learning_speed": 3}))
    elif what == "metrics-garbled":
        lines = (run / "metrics.jsonl").read_text().splitlines(keepends=True)
        (run / "metrics.jsonl").write_text("".join(lines[:3] + ["{not json\n"] + lines[3:]))
    elif what == "checkpoints-damaged":
        for f in (run / "checkpoints").rglob("*"):
            if f.is_file() and f.name != "DONE":
                f.write_bytes(b"")


# (command, damage, extra argv, words the one error line must hold)
FAULTS = [
    ("train", "config-truncated", ["--resume"], "config.json: damaged"),
    ("train", "config-empty", ["--resume"], "config.json: damaged"),
    ("train", "config-unknown-key", ["--resume"], "unknown keys ['learning_speed']"),
    ("train", "unmarked-config-truncated", ["--overwrite"], "config.json: damaged"),
    ("train", "unmarked-with-users-file", ["--overwrite"], "no .arbjax-output marker"),
    ("train", "marked-by-dataset", ["--overwrite"], "written by arbjax.rrt_dataset, not arbjax.train"),
    ("train", "marked-with-users-file", ["--overwrite"], "holds what arbjax.train did not write there (thesis.tex)"),
    ("train", "marked-with-recordings", ["--overwrite"], "holds what arbjax.train did not write there (teleop)"),
    ("train", "users-file-in-eval", ["--overwrite"], "holds what arbjax.train did not write there (eval/notes.txt)"),
    ("train", None, ["--resume", "--stop-after", "-1"], "--stop-after=-1: must be an integer >= 1"),
    ("train", None, ["--stop-after", "0", "--overwrite"], "--stop-after=0"),
    ("train", None, ["--resume", "--checkpoint-interval", "nan"], "--checkpoint-interval=nan"),
    ("train", "checkpoints-damaged", ["--resume"], "every checkpoint is damaged"),
    ("train", None, ["--resume", "--buffer-size", "1000000000000"], "--buffer-size=1000000000000"),
    ("train", None, ["--resume", "--variants", "combined,combined"], "--variants=combined,combined: names a variant twice"),
    ("train", None, ["--resume", "--actor-lr", "nan"], "--actor-lr=nan"),
    ("train", None, ["--resume", "--subpolicy", "RUN"], "not a sub-policy checkpoint"),
    ("evaluate", "config-truncated", [], "config.json: damaged"),
    ("evaluate", "config-unknown-key", [], "unknown keys"),
    ("evaluate", "metrics-garbled", [], "metrics.jsonl: line 4 is damaged"),
    *((command, damage, extra, "config.json: damaged, not JSON") for command, extra in (("train", ["--resume"]),
                                                                                      ("evaluate", []))
      for damage in ("config-nested-deeply", "config-int-of-5000-digits")),
    ("evaluate", "metrics-nested-deeply", [], "metrics.jsonl: line 4 is damaged"),
    *((command, "metrics-episode-a-string", extra, 'metrics.jsonl: line 4: episode="1": must be an integer')
      for command, extra in (("train", ["--resume"]), ("evaluate", []))),
    ("evaluate", "checkpoints-damaged", [], "every checkpoint is damaged"),
    ("evaluate", None, ["--out", "RUN/config.json"], "config.json is a file, not a folder"),
    ("evaluate", "user-folder-in-out", ["--out", "COPY/mine"], "mine: holds files that arbjax did not write"),
    *((command, damage, [], f'config.json: {key}={json.dumps(value)}: must be')
      for command in ("train", "evaluate", "diagnostics", "teleop")
      for damage, (key, value) in WRONG_TYPES.items()),
    *((command, damage, [], words) for command in ("evaluate", "diagnostics", "teleop") for damage, words in (
        ("config-seeds-huge", "config.json: seeds=1000000000000000000000000: must be an integer in [1, 2147483647]"),
        ("config-seeds-not-the-checkpoints", f"000002: holds 2 agents' actors, and config.json's seeds x variants is "
                                             f"{2**31}"))),
    ("evaluate", None, ["--episodes", str(2**40)], f"--episodes={2**40}: must be an integer in [2, 2147483647]"),
    ("evaluate", None, ["--include-aborted"], "--include-aborted: is for --recorded"),
    ("evaluate", None, ["--recorded", "RUN/config.json"], "config.json: is a file, not a folder of recorded episodes"),
    ("diagnostics", None, ["--episodes", str(2**40)], f"--episodes={2**40}: must be an integer in [1, 2147483647]"),
    ("diagnostics", None, ["--out", "RUN/config.json/diag"], "config.json is a file, not a folder"),
    ("diagnostics", "user-folder-in-out", ["--out", "COPY/mine"], "mine: holds files that arbjax did not write"),
    ("teleop", "user-folder-in-out", ["--record-dir", "COPY/mine"], "mine: holds files that arbjax did not write"),
    # Another command's folder (the run itself) as an output folder: nothing is written there.
    ("evaluate", None, ["--out", "COPY"], "written by arbjax.train, not arbjax.evaluate"),
    ("diagnostics", None, ["--out", "COPY"], "written by arbjax.train, not arbjax.diagnostics"),
    ("teleop", None, ["--record-dir", "COPY", "--actor-seed", "7"], "written by arbjax.train, not arbjax.teleop"),
]


@pytest.mark.parametrize("command, damage, extra, words", FAULTS)
def test_bad_inputs_and_damaged_files_are_one_line_and_touch_nothing(stopped_run, tmp_path, capsys,
                                                                     command, damage, extra, words):
    """Exit status 2, one line `error: ...` naming the file or flag, no traceback, and every
    file of the run folder as it was."""
    run = tmp_path / "run"
    shutil.copytree(stopped_run, run)
    _damage(run, damage)
    before = _snapshot(run)
    argv = [a.replace("RUN", str(stopped_run)).replace("COPY", str(run)) for a in extra]
    capsys.readouterr()
    if command == "train":
        status = train.main(TINY + ["--run", str(run)] + (["--resume"] if damage in WRONG_TYPES else []) + argv)
    elif command == "evaluate":
        status = evaluate.main(["--run", str(run), "--episodes", "2"] + argv)
    elif command == "diagnostics":
        status = diagnostics.main(["--run", str(run), "--episodes", "1"] + argv)
    else:
        status = teleop_cli.main(["--run", str(run)] + argv)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line and not line.startswith(("Failed to import", "warning:"))]
    assert status == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0], err
    assert "Traceback" not in err
    assert _snapshot(run) == before


def test_overwrite_never_touches_a_folder_the_user_made(stopped_run, tmp_path, capsys):
    """`--overwrite --run R` keeps the old run in a free name beside it (a user's `R.replaced`
    stays as it was), and deletes only the old run, once the new one has its first checkpoint."""
    run = tmp_path / "run"
    shutil.copytree(stopped_run, run)
    mine = tmp_path / "run.replaced"
    mine.mkdir()
    (mine / "thesis.tex").write_text("mine")
    assert train.main(TINY + ["--run", str(run), "--overwrite", "--stop-after", "2"]) == 0
    out = capsys.readouterr().out
    assert f"the old run is kept in {tmp_path / 'run.replaced-2'}" in out
    assert (mine / "thesis.tex").read_text() == "mine" and sorted(p.name for p in mine.iterdir()) == ["thesis.tex"]
    assert not (tmp_path / "run.replaced-2").exists() and runs.latest_checkpoint(run)[1] == 2
    assert (run / ".arbjax-output").exists()


def test_overwrite_of_a_path_through_dots_moves_the_run_itself(stopped_run, tmp_path, capsys, monkeypatch):
    """`--run R/checkpoints/..` names the run R: --overwrite moves R aside and replaces it, with
    nothing left beside it; `--run .` from inside R is one line, and nothing changes."""
    run = tmp_path / "run"
    shutil.copytree(stopped_run, run)
    before = _snapshot(run)
    monkeypatch.chdir(run)
    capsys.readouterr()
    assert train.main(TINY + ["--run", ".", "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert f"error: --overwrite: {run} is the current folder or holds it" in err and "Traceback" not in err, err
    assert _snapshot(run) == before
    monkeypatch.chdir(tmp_path)
    assert train.main(TINY + ["--run", str(run / "checkpoints" / ".."), "--overwrite", "--stop-after", "2"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    assert (run / ".arbjax-output").exists() and runs.latest_checkpoint(run)[1] == 2


def test_the_evaluation_folder_is_checked_before_the_training(stopped_run, tmp_path, capsys):
    """The evaluation at the end writes RUN/eval: a folder of the user's there is refused in one
    line before any episode is trained, and nothing of the run or of that folder changes."""
    run = tmp_path / "run"
    shutil.copytree(stopped_run, run)
    (run / "eval").mkdir()
    (run / "eval" / "thesis.tex").write_text("mine")
    before = _snapshot(run)
    capsys.readouterr()
    assert train.main([a for a in TINY if a != "--no-eval"] + ["--run", str(run), "--resume"]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line and not line.startswith("Failed to import")]
    assert lines == [f"error: --run={run / 'eval'}: holds files that arbjax did not write (no .arbjax-output "
                     "there); choose a new or empty folder"], err
    assert _snapshot(run) == before


def test_a_kills_temp_files_go_at_the_next_start(stopped_run, tmp_path):
    """What a kill mid-write left in a run folder (a config.json or metrics.jsonl half-written
    beside the file, a checkpoint half-saved) goes when the run is resumed; the run's own files stay."""
    run = tmp_path / "run"
    shutil.copytree(stopped_run, run)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid no process has now
    for name in (f".config.json.{dead.pid}.k2j3.tmp", f".metrics.jsonl.{dead.pid}.x9.tmp"):
        (run / name).write_text("{half")
    (run / "checkpoints" / "000004.partial").mkdir()
    (run / "checkpoints" / "000004.partial" / "_METADATA").write_text("{half")
    before = set(_snapshot(stopped_run))
    assert train.main(TINY + ["--run", str(run), "--resume", "--stop-after", "2"]) == 0  # nothing left to train
    assert set(_snapshot(run)) == before


def test_files_outside_a_run_are_refused_in_one_line(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    assert train.main(TINY + ["--run", str(tmp_path / "notes.txt"), "--overwrite"]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert evaluate.main(["--run", str(tmp_path)]) == 2
    assert "not a run folder (no config.json)" in capsys.readouterr().err
    assert (tmp_path / "notes.txt").read_text() == "mine"


KILLS = ("metrics-append@2", "checkpoint-done@1")


@pytest.fixture(scope="module")
def killed_runs(short_run, tmp_path_factory):
    """TINY uninterrupted (`short_run`, in this process, which fills the compilation cache), and
    TINY in fresh processes at once, each killed with SIGKILL at one of `KILLS` (arbjax.run.folder'
    fault points). They checkpoint after every chunk (`--checkpoint-interval 0`), so that a kill
    at the second chunk's metrics finds the first chunk's checkpoint to resume from."""
    root = tmp_path_factory.mktemp("kills")
    env = dict(os.environ)
    env.update(JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.2", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    procs = {fault: subprocess.Popen([sys.executable, "-m", "arbjax.train", *TINY, "--checkpoint-interval", "0",
                                      "--run", str(root / str(i))],
                                     env={**env, "ARBJAX_FAULT": fault}, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True)
             for i, fault in enumerate(KILLS)}
    done = {}
    for i, (fault, proc) in enumerate(procs.items()):
        _, err = proc.communicate(timeout=600)
        done[fault] = (root / str(i), proc.returncode, err)
    return short_run, done


def _checkpoint_leaves(run):
    import orbax.checkpoint as ocp

    path, _ = runs.latest_checkpoint(run)
    return path.name, jax.tree_util.tree_leaves(ocp.PyTreeCheckpointer().restore(path.resolve()))


@pytest.mark.parametrize("fault", KILLS)
def test_kill_9_at_any_point_resumes_to_the_same_run(killed_runs, fault):
    """A real SIGKILL mid-append of the metrics, and mid-checkpoint (orbax's files and the DONE
    marker written, the rename not done): --resume then ends with the uninterrupted run's metrics
    and final checkpoint, bit for bit."""
    full, killed = killed_runs
    run, status, err = killed[fault]
    assert status == -signal.SIGKILL, err[-2000:]
    assert train.main(TINY + ["--run", str(run), "--resume"]) == 0
    assert (run / "metrics.jsonl").read_bytes() == (full / "metrics.jsonl").read_bytes()
    (name_a, a), (name_b, b) = _checkpoint_leaves(full), _checkpoint_leaves(run)
    assert name_a == name_b == "000004" and len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_seed_an_env_variable_or_a_flag_mix_that_cannot_run_is_one_line(tmp_path, capsys, monkeypatch):
    """A --seed past int64 (evaluate, diagnostics) raised OverflowError after the run was loaded;
    a bad ARBJAX_* variable of a multi-host job raised a traceback; `diagnostics --run` silently
    diagnosed the run's own task where a task flag asked for another. Each is now one error line,
    exit 2, with nothing written."""
    from arbjax.errors import MARKER

    run = tmp_path / "run"
    run.mkdir()
    (run / MARKER).write_text(json.dumps({"written_by": "arbjax.train"}))
    runs.write_config(run, arbjax.TrainConfig())
    big = str(2**64)
    cases = [
        (evaluate.main, ["--run", str(run), "--seed", big, "--out", str(tmp_path / "eval")],
         f"error: --seed={big}: must be an integer in [-2**63, 2**63)"),
        (diagnostics.main, ["--seed", big, "--episodes", "2", "--users", "straight", "--out", str(tmp_path / "d1")],
         f"error: --seed={big}: must be an integer in [-2**63, 2**63)"),
        (diagnostics.main, ["--run", str(run), "--scene", "tall", "--episodes", "2", "--out", str(tmp_path / "d2")],
         f"error: --scene: a task option is for the task alone; --run={run} is diagnosed with its own options"),
    ]
    for main, argv, want in cases:
        assert main(argv) == 2, argv
        err = [line for line in capsys.readouterr().err.splitlines() if line and not line.startswith("Failed to import")]
        assert len(err) == 1 and err[0].startswith(want), err
    assert train.main(TINY + ["--run", str(tmp_path / "new"), "--devices", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --devices=0: must be an integer in [1, "), err  # not num_devices=
    for env in (("ARBJAX_NUM_PROCESSES", "two"), ("ARBJAX_PROCESS_ID", "0"), ("ARBJAX_COORDINATOR", "localhost:1234")):
        monkeypatch.setenv(*env)
    assert train.main(TINY + ["--run", str(tmp_path / "new")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: ARBJAX_NUM_PROCESSES='two': must be an integer"], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_a_relative_subpolicy_is_kept_as_the_folder_it_names(tmp_path, monkeypatch):
    """config.json kept `--subpolicy sp` as typed, so the run loaded only from the folder it was
    trained in (and from another folder holding an `sp`, that one, silently)."""
    from arbjax.run import training

    seen = []

    def stop(config, run_dir, **kwargs):
        seen.append(config.subpolicy)
        raise runs.UsageError("stopped here")

    monkeypatch.setattr(training, "check", stop)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(runs.UsageError, match="stopped here"):
        training.train(arbjax.TrainConfig(subpolicy="sp"), tmp_path / "run", progress=False)
    assert seen == [str(tmp_path / "sp")]
    # A run an older arbjax wrote with the relative path resumes with the same flag, from its folder.
    from arbjax.errors import MARKER

    monkeypatch.undo()
    monkeypatch.chdir(tmp_path)
    old = tmp_path / "old"
    old.mkdir()
    (old / MARKER).write_text(json.dumps({"written_by": "arbjax.train"}))
    config = arbjax.TrainConfig(subpolicy="sp")
    runs.write_config(old, config)
    training.check_run_folder(old, runs.portable(config), resume=True, overwrite=False)
    with pytest.raises(runs.UsageError, match="other options"):
        training.check_run_folder(old, runs.portable(config.replace(subpolicy="other")), resume=True, overwrite=False)


def test_lists_in_a_library_config_train_as_their_tuples(tmp_path, monkeypatch):
    """`TrainConfig(variants=[...])` from Python passed its checks, and its own run then refused a
    resume ("other options": the list against config.json's tuple). `train` keeps tuples."""
    from arbjax.run import training

    seen = []

    def stop(config, run_dir, **kwargs):
        seen.append(config)
        raise runs.UsageError("stopped here")

    monkeypatch.setattr(training, "check", stop)
    given = arbjax.TrainConfig(variants=["combined"], train_users=["straight"],
                               ddpg=arbjax.TrainConfig().ddpg.replace(actor_hidden=[16, 16]))
    with pytest.raises(runs.UsageError, match="stopped here"):
        training.train(given, tmp_path / "run", progress=False)
    (config,) = seen
    assert (config.variants, config.train_users, config.ddpg.actor_hidden) == (("combined",), ("straight",), (16, 16))
    assert runs.config_from_json(json.loads(json.dumps(runs.config_to_json(config)))) == config
