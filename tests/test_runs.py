"""Tests of arbjax.run.folder: the run folder's files, read back after what a kill or a disk can leave."""

import json
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arbjax.errors import UsageError, check_writable_folder, write_atomic
from arbjax.run import folder as runs
from arbjax.run.program import PRESETS, TrainConfig


def _rows(n):
    return [{"episode": e, "seed": 0, "variant": "combined", "episode_return": float(e), "episode_length": 10.0,
             "env/goal_reached": 1.0} for e in range(1, n + 1)]


def _write(run, rows, tail=""):
    run.mkdir(exist_ok=True)
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + tail)


def test_an_atomic_write_has_the_permissions_of_a_plain_write(tmp_path):
    """write_atomic's file is readable as `open(path, "w")`'s would be (0666 less the umask),
    not only by its owner (mkstemp's 0600)."""
    import os
    import stat

    write_atomic(tmp_path / "atomic.txt", "x")
    (tmp_path / "plain.txt").write_text("x")
    mode = lambda name: stat.S_IMODE(os.stat(tmp_path / name).st_mode)  # noqa: E731
    assert mode("atomic.txt") == mode("plain.txt")


def test_config_round_trip_and_atomic_write(tmp_path):
    config = PRESETS["paper"].replace(actor_input="scores", train_users=("noisy_1.0",))
    runs.write_config(tmp_path, config)
    assert runs.read_config(tmp_path) == config
    assert [p.name for p in tmp_path.iterdir()] == ["config.json"]  # no temporary file left
    assert runs.is_run_folder(tmp_path) and not runs.is_run_folder(tmp_path / "nope")


@pytest.mark.parametrize("text, words", [
    (None, "not a run folder"), ("", "damaged, not JSON"), ('{"version": 3, "seeds": 2', "damaged, not JSON"),
    ("[1, 2]", "not a run config"), ('{"version": 3, "colour": "red"}', "unknown keys ['colour']"),
    ('{"version": 9}', "version 9"), ('{"version": 3, "fused_update": "on"}', "GPU kernels that arbjax does not have"),
    ('{"version": 4.0}', "version 4.0"), ('{"version": true}', "version True"),
    ('{"version": 4, "seeds": 2, "seeds": 3}', "damaged, not JSON (the key 'seeds' is named twice in one object"),
    ('{"version": 4, "ddpg": {"gamma": 0.9, "gamma": 0.5}}', "the key 'gamma' is named twice"),
])
def test_a_bad_config_is_one_error_naming_the_file(tmp_path, text, words):
    if text is not None:
        (tmp_path / "config.json").write_text(text)
    with pytest.raises(UsageError, match="config.json|not a run folder") as err:
        runs.read_config(tmp_path)
    assert words in str(err.value) and str(tmp_path) in str(err.value)


# The cpu preset's config.json as version 3 wrote it, with the DDPG settings among the run's keys.
V3 = json.loads((pathlib.Path(__file__).parent / "config_v3.json").read_text())


def test_older_folders_keep_the_task_and_the_ddpg_settings_they_ran():
    assert runs.config_from_json(V3) == TrainConfig()
    changed = runs.config_from_json(V3 | {"episodes": 40, "gamma": 0.5, "batch_size": 32})
    assert changed == TrainConfig(ddpg=TrainConfig().ddpg.replace(num_episodes=40, gamma=0.5, batch_size=32))
    v2 = {k: v for k, v in V3.items() if k != "intent_cost"} | {"version": 2}
    assert runs.config_from_json(v2).intent_cost == "euclidean"
    v1 = {k: v for k, v in v2.items() if k not in ("scene", "intent_beta", "actor_delay_episodes")} | {"version": 1}
    old = runs.config_from_json(v1)
    assert (old.scene, old.intent_beta, old.intent_cost) == ("tall", 250.0, "euclidean")
    assert old.ddpg == TrainConfig().ddpg
    with pytest.raises(UsageError, match=r"unknown keys \['ddpg'\]"):
        runs.config_from_json(V3 | {"ddpg": {}})


def test_a_config_json_holds_the_whole_ddpg_config():
    data = runs.config_to_json(PRESETS["paper"])
    assert data["version"] == runs.RUN_VERSION == 4 and "episodes" not in data and "gamma" not in data
    assert data["ddpg"]["num_episodes"] == 200 and data["ddpg"]["episode_length"] == 80
    assert runs.config_from_json(json.loads(json.dumps(data))) == PRESETS["paper"]
    for bad, words in (({"colour": 1}, "unknown keys ['ddpg.colour']"), ([], "ddpg=[] is not an object"),
                       ({"actor_hidden": 16}, "ddpg.actor_hidden=16: must be a list of integers"),
                       ({"num_episodes": 10**30}, f"ddpg.num_episodes={10**30}: must be an integer in [1, 2147483647]"),
                       ({"critic_hidden": [2**31, 8]}, f"ddpg.critic_hidden=[{2**31}, 8]: must be a tuple of integers "
                                                       "in [1, 2147483647]")):
        with pytest.raises(UsageError, match=re.escape(words)):
            runs.config_from_json(data | {"ddpg": bad})
    with pytest.raises(UsageError, match=re.escape('train_users="straight": must be a list of strings')):
        runs.config_from_json(data | {"train_users": "straight"})
    # A folder written before train_users trained with every user, the default.
    assert runs.config_from_json({k: v for k, v in data.items() if k != "train_users"}).train_users == (
        "noisy_0.5", "noisy_1.0", "straight", "biased")


def test_metrics_reader_drops_a_cut_last_line_and_names_a_damaged_one(tmp_path):
    _write(tmp_path, _rows(3), tail='{"episode": 4, "se')  # a kill inside the append
    assert [r["episode"] for r in runs.read_metrics(tmp_path)] == [1, 2, 3]
    _write(tmp_path, _rows(3), tail='{"episode": 4, "se\n')  # cut, with a newline after it
    assert [r["episode"] for r in runs.read_metrics(tmp_path)] == [1, 2, 3]
    (tmp_path / "metrics.jsonl").write_text(json.dumps(_rows(1)[0]) + "\n{garbled\n" + json.dumps(_rows(2)[1]) + "\n")
    with pytest.raises(UsageError, match=r"metrics.jsonl: line 2 is damaged"):
        runs.read_metrics(tmp_path)
    assert runs.read_metrics(tmp_path / "none") == []


@pytest.mark.parametrize("change, words", [
    ({"episode": "1"}, 'line 2: episode="1": must be an integer in [1, 2147483647]'),
    ({"episode": None}, "line 2: episode=null: must be an integer in [1, 2147483647]"),
    ({"episode": 1.5}, "line 2: episode=1.5: must be an integer"),
    ({"episode": 10**30}, "line 2: episode=1000000000000000000000000000000: must be an integer in [1, 2147483647]"),
    ({"seed": "0"}, 'line 2: seed="0": must be an integer in [0, 1]'),
    ({"seed": 2}, "line 2: seed=2: must be an integer in [0, 1]"),
    ({"variant": 3}, "line 2: variant=3: must be a string"),
    ({"episode_return": "bad"}, 'line 2: episode_return="bad": must be a number'),
    ({"q_mean": [1.0]}, "line 2: q_mean=[1.0]: must be a number"),
    ({"episode_return": True}, "line 2: episode_return=true: must be a number"),
])
def test_a_metrics_row_of_the_wrong_types_is_named_with_its_line(tmp_path, change, words):
    _write(tmp_path, [_rows(2)[0], _rows(2)[1] | change, _rows(3)[2]])
    with pytest.raises(UsageError, match=re.escape(f"metrics.jsonl: {words}")):
        runs.read_metrics(tmp_path, seeds=2)
    row = {k: v for k, v in _rows(1)[0].items() if k != "episode_return"}
    _write(tmp_path, [row])
    with pytest.raises(UsageError, match=r"metrics.jsonl: line 1 is not a metrics row \(it needs episode, seed, "):
        runs.read_metrics(tmp_path)


def test_truncate_and_best_seeds_see_only_the_checkpoint_episodes(tmp_path):
    rows = _rows(30) + [r | {"seed": 1, "episode_return": 100.0 - r["episode"]} for r in _rows(30)]
    _write(tmp_path, rows)
    assert runs.best_seeds(tmp_path, ("combined",), 2) == {"combined": 1}  # 70.5 > 25.5 at the end
    assert runs.best_seeds(tmp_path, ("combined",), 2, upto=10) == {"combined": 1}
    runs.truncate_metrics(tmp_path, 20)
    assert max(r["episode"] for r in runs.read_metrics(tmp_path)) == 20
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.jsonl"]


def test_a_damaged_latest_checkpoint_falls_back_to_the_one_before(tmp_path):
    state = {"w": jnp.arange(6.0).reshape(2, 3), "step": jnp.int32(7)}
    runs.save_checkpoint(tmp_path, state, 10)
    runs.save_checkpoint(tmp_path, {"w": state["w"] + 1, "step": jnp.int32(8)}, 20)
    assert [e for _, e in runs.checkpoints(tmp_path)] == [10, 20]
    restored, episodes, path = runs.restore_latest(tmp_path, state)
    assert episodes == 20 and float(restored["w"][0, 0]) == 1.0
    # Damage the newest: every data file emptied (a truncated write).
    for f in (tmp_path / "checkpoints" / "000020").rglob("*"):
        if f.is_file() and f.name != "DONE":
            f.write_bytes(b"")
    warnings = []
    restored, episodes, path = runs.restore_latest(tmp_path, state, warnings.append)
    assert episodes == 10 and path.name == "000010"
    np.testing.assert_array_equal(restored["w"], state["w"])
    assert len(warnings) == 1 and "000020" in warnings[0] and "000010" in warnings[0]
    for f in (tmp_path / "checkpoints" / "000010").rglob("*"):
        if f.is_file() and f.name != "DONE":
            f.write_bytes(b"")
    with pytest.raises(UsageError, match="every checkpoint is damaged"):
        runs.restore_latest(tmp_path, state, warnings.append)
    assert runs.restore_latest(tmp_path / "empty", state) is None


def test_writable_folder_checks_create_nothing(tmp_path):
    check_writable_folder(tmp_path / "a" / "b", "--out")
    assert not (tmp_path / "a").exists()
    (tmp_path / "file").write_text("x")
    with pytest.raises(UsageError, match="--out=.*is a file"):
        check_writable_folder(tmp_path / "file" / "sub", "--out")
    write_atomic(tmp_path / "t.txt", "hello")
    assert (tmp_path / "t.txt").read_text() == "hello"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "t.txt"]


def test_the_task_options_reach_the_environment_and_the_decision_test():
    from arbjax.run.program import Program
    from arbjax.task import arbitration

    config = TrainConfig(peak_threshold=0.6, wrong_object_reward=-10.0, decision_test="peak").validate()
    assert config.env_config().reward_wrong_goal == -10.0 and TrainConfig().env_config().reward_wrong_goal == 0.0
    program = Program(config)
    assert program.env.config.reward_wrong_goal == -10.0
    assert program.arb_env.user_names == arbitration.TRAIN_USERS
    # --train-users: training draws from these users alone.
    alone = Program(config.replace(train_users=("biased",)))
    assert alone.arb_env.user_names == ("biased",)
    picked = jax.jit(jax.vmap(lambda k: alone.arb_env.reset(k).user_index))(jax.random.split(jax.random.key(0), 16))
    assert set(np.asarray(picked).tolist()) == {0}
    assert program.arbitration_env(arbitration.EVAL_USERS).vonmises_config.peak_threshold == 0.6


def test_checkpoints_pass_over_a_state_while_the_last_write_goes_on_and_always_write_the_last(tmp_path,
                                                                                               monkeypatch):
    """`training.Checkpoints`: a state offered while a write is going is passed over (the training
    does not wait), the last one waits for that write and is written, a write's error reaches the
    training, and over several processes (every_chunk) each state is written in turn."""
    import threading

    from arbjax.run import training

    release, writes = threading.Event(), []

    def slow_save(run, state, done):
        assert release.wait(10)
        writes.append((run, state, done))

    monkeypatch.setattr(runs, "save_checkpoint", slow_save)
    checkpoints = training.Checkpoints(tmp_path, interval=0)
    assert checkpoints.offer("s2", 2)
    assert not checkpoints.offer("s4", 4) and not checkpoints.offer("s6", 6)  # the first write still goes on
    release.set()
    assert checkpoints.offer("s8", 8, last=True)
    checkpoints.close()
    assert writes == [(tmp_path, "s2", 2), (tmp_path, "s8", 8)] and checkpoints.written == [2, 8]

    def full_disk(run, state, done):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(runs, "save_checkpoint", full_disk)
    failing = training.Checkpoints(tmp_path, interval=0)
    failing.offer("s2", 2)
    with pytest.raises(OSError, match="No space left"):
        failing.close()
    assert failing.written == []

    writes.clear()
    monkeypatch.setattr(runs, "save_checkpoint", lambda run, state, done: writes.append(done))
    every = training.Checkpoints(tmp_path, every_chunk=True)  # the interval does not apply
    assert all(every.offer(f"s{d}", d) for d in (2, 4, 6)) and writes == [2, 4, 6]
    every.close()


@pytest.mark.parametrize("interval, shown", [(-1, "-1"), (np.float32(-1), "np.float32(-1.0)"), (True, "True"),
                                             ("30", "'30'"), (10**400, "1000"), (float("nan"), "nan")])
def test_train_names_a_bad_checkpoint_interval_before_it_touches_a_file(tmp_path, interval, shown):
    from arbjax.run import training

    with pytest.raises(UsageError, match="^--checkpoint-interval=" + re.escape(shown)):
        training.train(PRESETS["cpu"], tmp_path / "r", checkpoint_interval=interval, progress=False)
    assert not (tmp_path / "r").exists()


def test_a_failed_checkpoint_write_is_raised_at_the_next_chunk_within_the_interval(tmp_path, monkeypatch):
    """A write that failed is raised when the next chunk's state is offered, though that state
    would be passed over for the interval."""
    from arbjax.run import training

    def full_disk(run, state, done):
        raise OSError(28, "No space left on device")

    now = [0.0]
    monkeypatch.setattr(runs, "save_checkpoint", full_disk)
    checkpoints = training.Checkpoints(tmp_path, interval=10, clock=lambda: now[0])
    now[0] = 10.0
    assert checkpoints.offer("s2", 2)
    assert isinstance(checkpoints._writing.exception(timeout=10), OSError)  # the write has failed
    now[0] = 11.0
    with pytest.raises(OSError, match="No space left"):
        checkpoints.offer("s4", 4)
    checkpoints.close()


def test_checkpoints_wait_out_the_interval_from_the_start_and_from_each_write(tmp_path, monkeypatch):
    """`training.Checkpoints(interval=10)` on a clock of the test's: a state offered within 10 s
    of the training's start or of the last write's start is passed over, the first one after is
    written, and the last is written whatever the clock says."""
    from arbjax.run import training

    now, writes = [100.0], []
    monkeypatch.setattr(runs, "save_checkpoint", lambda run, state, done: writes.append(done))
    checkpoints = training.Checkpoints(tmp_path, interval=10, clock=lambda: now[0])
    offered = []
    for done, t in ((2, 104.0), (4, 109.9), (6, 110.0), (8, 115.0), (10, 119.0), (12, 121.0), (14, 122.0)):
        now[0] = t
        offered.append(checkpoints.offer(f"s{done}", done))
        checkpoints.wait()
    now[0] = 123.0
    assert checkpoints.offer("s16", 16, last=True)
    checkpoints.close()
    assert offered == [False, False, True, False, False, True, False]
    assert writes == checkpoints.written == [6, 12, 16]


def test_every_reader_refuses_a_key_named_twice():
    """`errors.json_loads`, which the run's, the sub-policy's, the dataset's and the recordings'
    readers use: an object naming a key twice is damaged JSON, at any depth, not its last value."""
    from arbjax import errors

    assert errors.json_loads('{"a": {"b": 1}, "c": [{"b": 2}, {"b": 3}]}') == {"a": {"b": 1}, "c": [{"b": 2}, {"b": 3}]}
    for text, key in (('{"a": 1, "a": 1}', "a"), ('[{"x": {"y": 1, "z": 2, "y": 3}}]', "y")):
        with pytest.raises(json.JSONDecodeError, match=f"the key '{key}' is named twice"):
            errors.json_loads(text)


_HOLD_LOCK = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDONLY)
fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
print("held", flush=True)
time.sleep(60)
"""


def _marked_run(run, config):
    from arbjax.errors import MARKER

    run.mkdir()
    (run / MARKER).write_text(json.dumps({"written_by": "arbjax.train"}))
    runs.write_config(run, config)


def test_a_run_another_process_trains_is_refused_before_anything_changes(tmp_path):
    """Two trainers of one run folder mixed their metrics and checkpoints, each exiting 0 (and a
    resume deleted the other's half-written checkpoint): the trainer holds a lock on the folder
    (`folder.RunLock`), and a second `train` into it, resumed or `--overwrite`, is refused first."""
    import subprocess
    import sys

    from arbjax.run import training

    config = TrainConfig(seeds=1, chunk=2, ddpg=TrainConfig().ddpg.replace(
        num_episodes=4, warmup_episodes=1, actor_delay_episodes=1)).validate()
    run = tmp_path / "run"
    _marked_run(run, config)
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / "000004.partial").mkdir()  # the other trainer's checkpoint, half written
    before = sorted(p.relative_to(run) for p in run.rglob("*"))
    holder = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(run)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        for how in ({"resume": True}, {"overwrite": True}):
            with pytest.raises(UsageError, match=re.escape(f"--run={run}: another process is training into it")):
                training.train(config, run, progress=False, compile_cache=False, **how)
        with pytest.raises(UsageError, match="another process is training into it"):
            training._start_folder(run, config, resume=True, overwrite=False)  # past the check, as in a race
        assert sorted(p.relative_to(run) for p in run.rglob("*")) == before
    finally:
        holder.kill()
        holder.wait()
    lock = runs.RunLock(run)  # free again once the holder is gone
    with pytest.raises(UsageError, match="another process is training into it"):
        runs.check_not_training(run)
    lock.close()
    runs.check_not_training(run)


def test_a_resumed_runs_timings_add_its_segments(tmp_path, capsys):
    """timings.json held only the last segment's seconds: a resume of a finished run replaced a
    50 s set-up and its training with the resume's 1 s and nothing."""
    assert runs.read_timings(tmp_path) is None
    first = {"setup_s": 50.0, "train_s": 3.0, "env_steps": 568.0}
    write_atomic(tmp_path / "timings.json", json.dumps(first))
    both = runs.add_timings(runs.read_timings(tmp_path), {"setup_s": 1.5, "train_s": 0.5, "env_steps": 600.0})
    assert both == {"setup_s": 51.5, "train_s": 3.5, "segments": 2, "env_steps": 600.0}
    write_atomic(tmp_path / "timings.json", json.dumps(both))
    assert runs.add_timings(runs.read_timings(tmp_path), {"setup_s": 1, "train_s": 1, "env_steps": 1})["segments"] == 3
    for damaged in ("{half", '{"setup_s": "50", "train_s": 3}', "[1]"):
        (tmp_path / "timings.json").write_text(damaged)
        assert runs.read_timings(tmp_path) is None
        assert "timings.json: damaged" in capsys.readouterr().err
    assert runs.add_timings(None, first) == {**first, "segments": 1}


def test_a_failed_saves_orbax_folder_goes_at_the_next_start(tmp_path):
    """orbax writes `NNNNNN.partial` through `NNNNNN.partial.orbax-checkpoint-tmp`; a save that
    failed (a full disk) left that folder after every restart."""
    run = tmp_path / "run"
    _marked_run(run, TrainConfig())
    root = run / "checkpoints"
    for name in ("000002", "000004.partial", "000006.partial.orbax-checkpoint-tmp", "notes.partial.orbax-checkpoint-tmp"):
        (root / name).mkdir(parents=True)
    runs.remove_partial_checkpoints(run)
    assert sorted(p.name for p in root.iterdir()) == ["000002", "notes.partial.orbax-checkpoint-tmp"]


def test_a_config_of_numpy_numbers_and_paths_is_written_as_json(tmp_path):
    """The library's `TrainConfig` takes NumPy numbers and paths (its checks do), and config.json
    raised a TypeError for them after the folder was made, leaving a folder no resume could read."""
    config = TrainConfig(seed=np.int64(3), subpolicy=pathlib.Path("/data/sp"),
                         ddpg=TrainConfig().ddpg.replace(actor_lr=np.float32(1e-3))).validate()
    runs.write_config(tmp_path, config)
    back = runs.read_config(tmp_path)
    assert (back.seed, back.subpolicy, back.ddpg.actor_lr) == (3, "/data/sp", float(np.float32(1e-3)))


def test_a_number_past_float32_is_refused(tmp_path):
    """The programs' floats are float32, where 1e39 is inf: it passed as finite and gave NaNs."""
    for field, flag, value in (("intent_beta", "--intent-beta", 1e39), ("collision_reward", "--collision-reward", -1e39)):
        with pytest.raises(ValueError, match=re.escape(f"{flag}={value}: must be a finite number")):
            TrainConfig(**{field: value}).validate()
    TrainConfig(intent_beta=1e30).validate()


def test_a_full_disk_is_one_error_line_and_the_half_checkpoint_goes(tmp_path, capsys, monkeypatch):
    """A training on a full disk printed a wall of orbax's tracebacks (33 on a 3 MiB tmpfs) and
    left the failed save's folder behind. The save is now an ENOSPC `OSError` naming the
    checkpoint, its half-written folders removed, and each command prints it as one line."""
    import errno

    import orbax.checkpoint as ocp

    from arbjax import errors

    def full(self, directory, *args, **kwargs):
        half = pathlib.Path(str(directory) + ".orbax-checkpoint-tmp")
        (half / "d").mkdir(parents=True)
        (half / "d" / "chunk").write_bytes(b"\0" * 100)
        raise ValueError(f'RESOURCE_EXHAUSTED: Error writing "x" in OCDBT database at local file "{half}/": '
                         "Failed to write 18294 bytes to file 15: No space left on device [os_error_code='28']")

    monkeypatch.setattr(ocp.PyTreeCheckpointer, "save", full)
    with pytest.raises(OSError) as err:
        runs.save_checkpoint(tmp_path, {"a": np.zeros(2)}, 14)
    assert err.value.errno == errno.ENOSPC and err.value.filename == str((tmp_path / "checkpoints" / "000014").resolve())
    assert list((tmp_path / "checkpoints").iterdir()) == []

    def body(e):
        def main():
            raise e
        return main

    assert errors.run_cli(body(err.value)) == 1
    assert capsys.readouterr().err.splitlines() == [
        f"error: {err.value.filename}: no space left on the device (what was written before stays; free some and "
        "run the command again, a training with --resume)"]
    with pytest.raises(PermissionError):  # any other OSError is not this one
        errors.run_cli(body(PermissionError(errno.EACCES, "Permission denied", "/x")))


def test_a_training_that_fails_ends_the_checkpoint_write_in_flight_first(tmp_path, monkeypatch):
    """An error mid-training (here the second chunk's metrics write) is raised once the checkpoint
    write in flight has ended: the checkpoint is whole, none is left half-written, and the
    process cannot exit under the write."""
    import time

    from tiny import TINY

    from arbjax import train as train_cli
    from arbjax.run import training

    config = train_cli.parse_args(TINY)[0]
    save, append = runs.save_checkpoint, runs.append_metrics

    def slow_save(run, state, done):
        time.sleep(2.0)  # still writing when the next chunk's metrics fail
        return save(run, state, done)

    def failing_append(run, cfg, metrics, done):
        if done > 0:
            raise RuntimeError("the metrics file went away")
        return append(run, cfg, metrics, done)

    monkeypatch.setattr(runs, "save_checkpoint", slow_save)
    monkeypatch.setattr(runs, "append_metrics", failing_append)
    with pytest.raises(RuntimeError, match="the metrics file went away"):
        training.train(config, tmp_path / "r", progress=False, checkpoint_interval=0)
    kept = sorted(p.name for p in (tmp_path / "r" / "checkpoints").iterdir())
    assert kept == ["000002"] and (tmp_path / "r" / "checkpoints" / "000002" / "DONE").is_file(), kept
