"""Sub-policies: the shipped checkpoint solves the task alone; checkpoints refuse mismatches."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arbjax import env as env_lib
from arbjax import errors, subpolicy
from arbjax.errors import UsageError
from arbjax.subpolicy.checkpoint import CHECKPOINT_ENTRIES
from arbjax.task import arbitration, users


@pytest.mark.slow
def test_robot_only_control_solves_the_task(env, policy):
    # Measured on 1000 episodes when the checkpoint was made: 95.9% reach the goal with no
    # whole-arm collision. 400 fresh episodes: the bar 0.93 is ~3 standard errors below 0.959.
    stats = subpolicy.summarise_rollouts(
        subpolicy.robot_only_rollouts(env, policy, jax.random.PRNGKey(123), 400))
    assert stats["success_without_collision"] >= 0.93, stats


def test_all_goals_at_once_and_norm_clipped(env, policy):
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    actions = jax.jit(policy.all_goals)(state.obs)
    assert actions.shape == (3, 2)
    assert np.all(np.linalg.norm(np.asarray(actions), axis=-1) <= env.config.max_speed + 1e-6)
    # Each goal's action heads (roughly) toward its own goal side at the start: distinct actions.
    assert np.linalg.norm(np.asarray(actions[0] - actions[2])) > 1e-3


def test_inference_network_equals_the_flax_module_and_is_one_program_everywhere(env, policy):
    x = jax.random.normal(jax.random.PRNGKey(3), (5, policy.config.num_features))
    depth = len(policy.config.hidden)
    want = jax.jit(lambda x: subpolicy.MLP(policy.config.hidden).apply(policy.params, x))(x)
    np.testing.assert_array_equal(jax.jit(lambda x: subpolicy.apply_mlp(policy.params, x, depth))(x), want)
    # The GPU is given the program the CPU compiles (no per-platform branch): a layer a product.
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    for platform in ("cuda", "cpu"):
        text = jax.jit(policy.all_goals).trace(state.obs).lower(lowering_platforms=(platform,)).as_text()
        assert text.count("dot_general") == depth + 1, platform


def test_checkpoint_round_trip_and_refusals(tmp_path, env, policy):
    out = subpolicy.save(policy, tmp_path / "ckpt")
    again = subpolicy.load(out, env.config)
    state = env.reset(jax.random.PRNGKey(1))
    np.testing.assert_allclose(again.all_goals(state.obs), policy.all_goals(state.obs), atol=1e-6)
    with pytest.raises(FileExistsError):
        subpolicy.save(policy, out)
    with pytest.raises(ValueError, match="another environment config"):
        subpolicy.load(out, env.config.replace(max_speed=0.1))
    subpolicy.load(out, env.config.replace(end_at_any_goal=False))  # the ending rule is not the demonstrations'
    meta = json.loads((out / "config.json").read_text())
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    meta["version"] = 99
    (bad / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="version 99"):
        subpolicy.load(bad)
    with pytest.raises(ValueError, match="config.json missing"):
        subpolicy.load(tmp_path / "nowhere")
    (tmp_path / "bad" / "config.json").unlink()
    (tmp_path / "bad" / "config.json").mkdir()  # a folder where the file belongs
    with pytest.raises(ValueError, match=r"bad/config.json: damaged config \(\[Errno 21\]"):
        subpolicy.load(tmp_path / "bad")
    # --overwrite replaces only a checkpoint folder arbjax wrote; a killed save's folder goes.
    (tmp_path / "ckpt.tmp").mkdir()
    (tmp_path / "ckpt.tmp" / "thesis.tex").write_text("mine")  # the user's, beside the checkpoint
    unfinished = tmp_path / "ckpt.tmp-2"
    unfinished.mkdir()
    (unfinished / ".arbjax-output").write_text(json.dumps({"written_by": "arbjax.subpolicy", "unfinished": True}))
    assert subpolicy.save(policy, out, overwrite=True) == out and subpolicy.load(out, env.config)
    assert (tmp_path / "ckpt.tmp" / "thesis.tex").read_text() == "mine" and not unfinished.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad", "ckpt", "ckpt.tmp"]
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("mine")
    with pytest.raises(FileExistsError, match="not a sub-policy folder arbjax wrote"):
        subpolicy.save(policy, mine, overwrite=True)
    assert sorted(p.name for p in mine.iterdir()) == ["thesis.tex"]
    # A checkpoint folder of arbjax's that also holds a file of the user's is not replaced.
    (out / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match=r"ckpt: holds what arbjax.subpolicy did not write there \(notes.txt\)"):
        subpolicy.save(policy, out, overwrite=True)
    with pytest.raises(UsageError, match=r"^--overwrite: .*ckpt holds what arbjax.subpolicy did not write there"):
        errors.check_overwrite(out, subpolicy.WRITER, own=CHECKPOINT_ENTRIES)
    assert (out / "notes.txt").read_text() == "mine" and subpolicy.load(out, env.config)
    (out / "notes.txt").unlink()
    # A checkpoint without the marker (an older arbjax's, or copied by hand) is not replaced either.
    (out / ".arbjax-output").unlink()
    with pytest.raises(FileExistsError, match="not a sub-policy folder arbjax wrote"):
        subpolicy.save(policy, out, overwrite=True)
    assert subpolicy.load(out, env.config) and not (out / ".arbjax-output").exists()


@pytest.mark.slow
def test_imitation_fits_a_known_policy(env):
    # Demonstrations from an analytic policy (unit vector to the goal at 0.8 of top speed):
    # imitation must reproduce it on held-out trajectories.
    rng = np.random.default_rng(0)
    n = 4000
    pos = rng.uniform([0.2, -0.6], [0.7, -0.1], size=(n, 2))
    goal = rng.uniform([0.6, -0.55], [0.7, -0.15], size=(n, 2))
    d = goal - pos
    action = 0.8 * env.config.max_speed * d / np.linalg.norm(d, axis=-1, keepdims=True)
    samples = {"gripper_pos": pos, "gripper_vel": np.zeros((n, 2)), "rot": np.tile([1.0, 0.0], (n, 1)),
               "obstacle_pos": np.tile([0.45, -0.35], (n, 1)), "obstacle_radius": np.full(n, 0.04),
               "goal": goal, "action": action, "trajectory": np.arange(n) // 10}
    cfg = subpolicy.default_config().replace(steps=1500, hidden=(64, 64))
    _, metrics = subpolicy.train(samples, env.config, cfg)
    # An untrained network (output ~0) has MSE ~0.64 = |0.8 v|^2 / v^2 and cosine ~0.
    assert metrics["heldout_cosine"] > 0.99 and metrics["heldout_mse"] < 0.03, metrics


@pytest.mark.slow
def test_straight_user_hits_the_obstacle_where_the_line_crosses_it(env, policy):
    # Scenes whose straight start-to-goal segment passes within (obstacle radius + gripper
    # radius) of the obstacle centre: the Straight user must collide there.
    straight = users.make_user(arbitration.user_config("straight", env.config.max_speed), policy)

    def episode(key):
        s = env.reset(key)
        u = straight.init(key, s.obs, s.info["true_goal"])

        def body(carry, k):
            s, u = carry
            a, u = straight.act(k, s.obs, s.info["true_goal"], u)
            nxt = env.step(s, a)
            nxt = env_lib.hold_when_done(s, nxt)
            return (nxt, u), (1 - s.done) * nxt.metrics["collision"]

        _, col = jax.lax.scan(body, (s, u), jax.random.split(key, env.config.episode_length))
        scene = s.info["scene"]
        start, goal = scene.start_pos, scene.goal_pos[s.info["true_goal"]]
        d = goal - start
        t = jnp.clip(jnp.dot(scene.obstacle_pos - start, d) / jnp.dot(d, d), 0, 1)
        miss = jnp.linalg.norm(start + t * d - scene.obstacle_pos)
        return col.sum(), miss - scene.obstacle_radius

    collisions, gap = jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(7), 200))
    # The hand's capsules reach 2 cm past the line over the 12 cm obstacle's rounded top
    # (3 cm beside its upright part): every line within 2 cm of its surface collides, and
    # lines well clear of it do not.
    crossing, clear = np.asarray(gap) < 0.02, np.asarray(gap) > 0.04
    assert crossing.sum() > 10 and clear.sum() > 10
    assert np.all(np.asarray(collisions)[crossing] > 0)
    assert np.all(np.asarray(collisions)[clear] == 0)


def test_the_paper_state_has_no_velocity_and_each_scene_ships_its_own(env, policy):
    """Sec. IV-B's state (position, rotation, obstacle): the shipped sub-policy ignores the
    gripper's velocity; the "tall" scene's (the earlier one) reads it; other scenes ship none."""
    state = env.reset(jax.random.PRNGKey(4))
    moving = state.obs.replace(gripper_vel=jnp.asarray([0.1, -0.1]))
    assert policy.config.inputs == "position"
    np.testing.assert_array_equal(policy.all_goals(moving), policy.all_goals(state.obs))
    tall_env = env_lib.BaxterReach(env_lib.scene_config("tall"))
    tall = subpolicy.load(None, tall_env.config)
    assert tall.config.inputs == "position_velocity"
    still = tall_env.reset(jax.random.PRNGKey(4)).obs
    assert float(jnp.abs(tall.all_goals(still.replace(gripper_vel=jnp.asarray([0.1, -0.1])))
                         - tall.all_goals(still)).max()) > 1e-3
    with pytest.raises(ValueError, match="no sub-policy ships"):
        subpolicy.load(None, env.config.replace(obstacle_height=0.3))


def test_cli_checks_every_option_before_training_in_one_line(tmp_path, capsys):
    """Bad options are one `error:` line and exit 2 before the dataset is read, with no runpy
    warning (`python -m arbjax.subpolicy` runs `arbjax/subpolicy/__main__.py`, which the package
    does not import); nothing of the user's is touched."""
    import os
    import pathlib
    import subprocess
    import sys

    from arbjax.subpolicy import __main__ as cli

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("mine")
    # A folder another command of arbjax's wrote (a run), and an unmarked one that looks like a checkpoint.
    run = tmp_path / "run"
    run.mkdir()
    (run / ".arbjax-output").write_text(json.dumps({"written_by": "arbjax.train"}))
    unmarked = tmp_path / "unmarked"
    unmarked.mkdir()
    (unmarked / "config.json").write_text(json.dumps({"subpolicy": {}}))
    base = ["--dataset", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "out")]
    for extra, words in ((["--eval-episodes", "0"], "--eval-episodes=0: must be an integer in [1, 100000]"),
                         (["--eval-episodes", str(10**6)], "--eval-episodes=1000000: must be an integer in [1, 100000]"),
                         (["--steps", "0"], "--steps=0: must be an integer in [1, 2147483647]"),
                         (["--batch-size", str(2**31)], f"--batch-size={2**31}: must be an integer in [1, 2147483647]"),
                         # A network or batch past any machine's memory (the kernel's OOM killer, else).
                         (["--hidden", str(10**9)], f"--hidden={10**9} with --batch-size=512: the training needs about "
                                                    "4023.3 GiB (14000000002 parameters), more than 80% of this machine's"),
                         (["--batch-size", str(10**9)], f"--hidden=128 128 128 with --batch-size={10**9}: the training "
                                                        "needs about 2957.9 GiB"),
                         (["--out", str(mine)], "exists; pass --overwrite"),
                         (["--out", str(mine), "--overwrite"], "no .arbjax-output marker"),
                         (["--out", str(run), "--overwrite"], "written by arbjax.train, not arbjax.subpolicy"),
                         (["--out", str(unmarked), "--overwrite"], "no .arbjax-output marker")):
        assert cli.main(base + extra) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("error: ") and words in err, err
    root = pathlib.Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-m", "arbjax.subpolicy", *base, "--eval-episodes", "-1"],
                          capture_output=True, text=True, cwd=root, env={**os.environ, "PYTHONPATH": str(root)},
                          timeout=120)
    lines = [line for line in proc.stderr.splitlines() if line and not line.startswith("Failed to import")]
    assert proc.returncode == 2 and lines == ["error: --eval-episodes=-1: must be an integer in [1, 100000]"], proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine", "run", "unmarked"]
    assert (mine / "thesis.tex").read_text() == "mine" and sorted(p.name for p in run.iterdir()) == [".arbjax-output"]


def test_cli_removes_a_killed_saves_folder_before_training(tmp_path, monkeypatch):
    """The folder a save killed midway left beside --out (`OUT.tmp`, marked unfinished) goes at
    the next start, before the training; one of a save still running, and the user's, stay."""
    import os
    import subprocess
    import sys
    import types

    import arbjax.rrt_dataset
    from arbjax.subpolicy import __main__ as cli

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid no process has now
    killed, running, mine = tmp_path / "out.tmp", tmp_path / "out.tmp-2", tmp_path / "out.tmp-3"
    for folder, pid in ((killed, dead.pid), (running, os.getpid())):
        folder.mkdir()
        (folder / ".arbjax-output").write_text(json.dumps({"written_by": "arbjax.subpolicy", "unfinished": True,
                                                           "pid": pid}))
    mine.mkdir()
    (mine / "thesis.tex").write_text("mine")
    fake = types.SimpleNamespace(meta=types.SimpleNamespace(env_config=None), samples=dict, num_trajectories=1)
    monkeypatch.setattr(arbjax.rrt_dataset, "load", lambda path: fake)

    def train(*args, **kwargs):
        left = sorted(p.name for p in tmp_path.iterdir())
        raise RuntimeError(f"training started beside {left}")

    monkeypatch.setattr(subpolicy, "train", train)
    with pytest.raises(RuntimeError, match=r"training started beside \['out.tmp-2', 'out.tmp-3'\]"):
        cli.main(["--dataset", str(tmp_path / "ds.npz"), "--out", str(tmp_path / "out")])
    assert (mine / "thesis.tex").read_text() == "mine"


_DAMAGED_LOADS = """
import sys
from arbjax import subpolicy
for _ in range(10):
    try:
        subpolicy.load(sys.argv[1])
    except ValueError as err:
        assert "could not restore the parameters" in str(err), err
class Other:
    def __del__(self):
        raise KeyError("another unraisable error")
Other()
import time; time.sleep(0.3)  # for the last reads still in flight
"""


def test_a_damaged_checkpoint_is_the_error_alone(tmp_path):
    """orbax's reads still in flight when the first one fails complete into its closed event loop:
    without `errors.quiet_failed_restore` each was an unraisable "Event loop is closed" traceback
    or an asyncio "Task exception was never retrieved" log after the error (17 in 10 loads here).
    Other unraisable errors are still reported."""
    import subprocess
    import sys

    bad = tmp_path / "damaged"
    shutil.copytree(subpolicy.packaged_checkpoint(), bad)
    for chunk in (bad / "params").rglob("ocdbt.process_0/d/*"):
        chunk.write_bytes(b"\0" * 40)  # each parameter file cut short
    proc = subprocess.run([sys.executable, "-c", _DAMAGED_LOADS, str(bad)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "Event loop is closed" not in proc.stderr and "never retrieved" not in proc.stderr, proc.stderr
    assert proc.stderr.count("Traceback") == 1 and "another unraisable error" in proc.stderr, proc.stderr
