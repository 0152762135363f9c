"""Teleoperation: the human-in-the-loop step, messages, the HTTP front, recordings, replay."""

import http.client
import json
import shutil
import socket
import time
import types

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from teleop_fixtures import loaded_run

from arbjax import evaluate, vonmises
from arbjax.report import tables
from arbjax.task import arbitration, users
from arbjax.task import methods as methods_lib
from arbjax.teleop import __main__ as teleop_cli
from arbjax.teleop import core, recording, server

pytestmark = pytest.mark.slow  # whole training runs, planning or servers: `-m "not slow"` skips them

G = 3


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return loaded_run(tmp_path_factory)[0]


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    """The tiny run's actors and the server's compiled reset and tick (`CompiledStep`)."""
    return loaded_run(tmp_path_factory)[1:]


def make_session(loaded, tmp_path, **kw):
    run, compiled = loaded
    config = server.TeleopConfig(record_dir=str(tmp_path / "rec"), end_pause_s=0.0, **kw)
    return server.Session(run, config, compiled)


def frame(session):
    return json.loads(session.wait_frame(-1, 0)[1])


def toward_goal(f):
    d = np.asarray(f["scene"]["goals"][f["goal"]]) - np.asarray(f["gripper"])
    return (d / max(np.linalg.norm(d), 1e-9)).tolist()


def drive_episode(session, limit=200):
    """Ticks the session by hand, the person heading straight at the goal, until it ends."""
    for _ in range(limit):
        f = frame(session)
        if f["phase"] == "ended":
            return f
        if f["goal"] is not None:
            session.post({"type": "input", "action": toward_goal(f)})
        session.tick()
    raise AssertionError("the episode did not end")


# ------------------------------------------------------------------ the pure step
def test_server_step_equals_the_arbitration_env_for_every_method(loaded):
    """The server's compiled tick, fed the simulated user's a^H, reproduces ArbitrationEnv and
    evaluate's act (reset by the same scene key, the run's actors)."""
    lr, compiled = loaded
    env, policy, pair = lr.env, lr.policy, lr.actor_params
    arb = arbitration.ArbitrationEnv(env, policy, user_names=("noisy_0.5",))
    actor = arbitration.Actor()

    @jax.jit
    def arb_step(s, method):
        params = jax.tree_util.tree_map(lambda x: x[jnp.clip(method, 0, 1)], pair)
        a = jnp.where(method < 2, actor.apply(params, s.obs),
                      jnp.where(method == 2, s.user_action, methods_lib.blend_action(s.obs, s.user_action, G)))
        return arb.step(s, a)

    reset = jax.jit(arb.reset_with_user)
    spread = []
    for method in range(4):
        key = jax.random.PRNGKey(10 + method)
        s = reset(key, 0)
        key_scene = jax.random.split(jax.random.split(key, 4)[0])[0]  # reset_with_user -> env.reset
        ts, _ = compiled.reset(key_scene, s.base.info["true_goal"])
        np.testing.assert_array_equal(ts.base.obs.gripper_pos, s.base.obs.gripper_pos)
        for _ in range(20):
            s2 = arb_step(s, jnp.int32(method))
            ts, rec, view = compiled.step(pair, ts, s.user_action, jnp.int32(method))
            for name, want, got in (
                    ("pos", s2.base.obs.gripper_pos, ts.base.obs.gripper_pos),
                    ("a_s", s2.info["extras"]["executed_action"], rec["executed_action"]),
                    ("scores", s.scores, rec["scores"]), ("sub", s.sub_actions, rec["sub_actions"]),
                    ("dist_h", s2.metrics["dist_to_human"], rec["dist_to_human"]),
                    ("dist_p", s2.metrics["dist_to_predicted"], rec["dist_to_predicted"]),
                    ("multi", vonmises.is_decision_point(s.sub_actions, s.scores, arb.vonmises_config),
                     rec["multimodal"]),
                    ("reward", s2.reward, rec["reward"]), ("view", s2.base.obs.gripper_pos, view["gripper_pos"])):
                np.testing.assert_allclose(np.asarray(got, np.float32), np.asarray(want, np.float32), atol=2e-5,
                                           err_msg=f"{name}, method {method}")
            spread.append(np.asarray(rec["executed_action"] - rec["user_action"]))
            s = s2
    # The methods differ (the comparison is not vacuous): Direct executes a^H, the others do not.
    spread = np.abs(np.asarray(spread).reshape(4, 20, 2)).max(axis=(1, 2))
    assert spread[2] < 1e-6 and min(spread[0], spread[1], spread[3]) > 0.05, spread


def test_server_step_compiles_once_and_sanitises_actions(loaded):
    lr, compiled = loaded
    s, _ = compiled.reset(jax.random.PRNGKey(0), jnp.int32(1))
    for method, action in [(0, [0.3, 0.1]), (1, [np.nan, 1.0]), (2, [3.0, 4.0]), (3, [0.0, -np.inf]),
                           (2, [np.nan, np.nan])]:
        nxt, rec, view = compiled.step(lr.actor_params, s, jnp.asarray(action, jnp.float32), jnp.int32(method))
        chex.assert_tree_all_finite((nxt, rec, view))
        chex.assert_shape(rec["sub_actions"], (G, 2))
        chex.assert_shape(view["density"], (core.DENSITY_ANGLES,))
        assert float(jnp.linalg.norm(rec["executed_action"])) <= 1 + 1e-5
        if method == 2:  # Direct: a^S = a^H, non-finite parts 0, norm clipped (3, 4) -> (0.6, 0.8)
            want = [0.6, 0.8] if np.isfinite(action).all() else [0.0, 0.0]
            np.testing.assert_allclose(rec["executed_action"], want, atol=1e-6)
        s = nxt
    # One executable for every method and action, the session's own ticks included.
    assert compiled.step._cache_size() == 1 and compiled.reset._cache_size() == 1


def test_recorded_action_replays_by_time_step_and_holds_the_last():
    actions = jnp.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5], [0.5, 0.5], [0.5, 0.5]])  # length 3, padded
    for t, want in [(0, [1, 0]), (1, [0, 1]), (2, [0.5, 0.5]), (4, [0.5, 0.5]), (40, [0.5, 0.5]), (-1, [1, 0])]:
        np.testing.assert_array_equal(users.recorded_action(actions, 3, t), want)
    f = jax.jit(users.recorded_action)
    # Length 2: the last recorded action is row 1, whatever the padding holds.
    np.testing.assert_array_equal(f(actions, jnp.int32(2), jnp.int32(9)), [0.0, 1.0])


# ------------------------------------------------------------------ messages
METHODS = ("combined", "env", "direct", "blend")


def test_good_messages_parse():
    p = server.parse_message
    assert p(b'{"type": "input", "action": [0.5, -1]}', G, METHODS) == {"type": "input", "action": [0.5, -1.0]}
    assert p(b'{"type": "goal", "goal": 2}', G, METHODS) == {"type": "goal", "goal": 2}
    assert p(b'{"type": "goal", "goal": null}', G, METHODS) == {"type": "goal", "goal": None}
    assert p(b'{"type": "method", "method": "blend"}', G, METHODS)["method"] == "blend"
    assert p(b'{"type": "abort"}', G, METHODS) == {"type": "abort"}


@pytest.mark.parametrize("body, reason", [
    (b"not json", "not JSON"),
    (b"\xff\xfe", "not UTF-8"),
    (b"[1, 2]", "JSON list"),
    (b'{"type": "jump"}', "type='jump'"),
    (b'{"action": [0, 0]}', "type=None"),
    (b'{"type": "input", "action": [NaN, 0]}', "NaN"),
    (b'{"type": "input", "action": [Infinity, 0]}', "Infinity"),
    (b'{"type": "input", "action": [1e999, 0]}', "action[0]=inf"),
    (b'{"type": "input", "action": [1.5, 0]}', "action[0]=1.5 outside [-1, 1]"),
    (b'{"type": "input", "action": [0, true]}', "action[1]=True"),
    (b'{"type": "input", "action": [0, "1"]}', "action[1]='1'"),
    (b'{"type": "input", "action": [1]}', "action=[1]"),
    (b'{"type": "input", "action": [0, 0], "speed": 3}', "unexpected fields ['speed']"),
    (b'{"type": "input"}', "missing fields ['action']"),
    (b'{"type": "goal", "goal": 3}', "goal=3"),
    (b'{"type": "goal", "goal": 1.0}', "goal=1.0"),
    (b'{"type": "goal", "goal": false}', "goal=False"),
    (b'{"type": "method", "method": "telepathy"}', "method='telepathy'"),
    (b'{"type": "input", "action": [0, 0], "pad": "' + b"x" * 2000 + b'"}', "more than 1024"),
])
def test_bad_messages_are_rejected_with_a_reason(body, reason):
    with pytest.raises(server.MessageError) as err:
        server.parse_message(body, G, METHODS)
    assert reason in str(err.value)


# ------------------------------------------------------------------ recordings
def synthetic_episode(steps=5, outcome="success"):
    rng = np.random.default_rng(0)
    a = rng.uniform(-0.7, 0.7, (steps, 2))
    arrays = {
        "goal_pos": rng.uniform(size=(G, 2)), "obstacle_pos": [0.45, -0.35], "obstacle_radius": 0.04,
        "start_pos": [0.25, -0.35], "human_action": a, "executed_action": a[::-1],
        "sub_actions": rng.uniform(-1, 1, (steps, G, 2)), "scores": np.full((steps, G), 1 / G),
        "multimodal": np.arange(steps) % 2 == 0, "method": np.full(steps, 2), "collision": np.zeros(steps),
        "boundary": np.zeros(steps), "reward": np.zeros(steps), "input_age_s": np.full(steps, 0.01),
        "wall_time_s": np.arange(steps) * 0.05, "gripper_pos": rng.uniform(size=(steps + 1, 2)),
        "qpos": rng.uniform(size=(steps + 1, 7)),
    }
    meta = {"method": "direct", "true_goal": 1, "goal_source": "chosen", "outcome": outcome, "steps": steps,
            "collision_steps": 0, "episode": 1, "seed": 0, "rate_hz": 20.0, "started_at": "2026-01-01T00:00:00",
            "duration_s": 0.25, "run": "r", "checkpoint": "000000", "actor_seeds": {"combined": 0},
            "episode_length": 80, "dt": 0.1, "max_speed": 0.15}
    return meta, arrays


def test_recording_round_trip_never_overwrites(tmp_path, monkeypatch):
    meta, arrays = synthetic_episode()
    p1 = recording.save_episode(tmp_path, meta, arrays)
    p2 = recording.save_episode(tmp_path, {**meta, "episode": 2}, arrays)
    assert [p1.name, p2.name] == ["episode_00001.npz", "episode_00002.npz"]
    back = recording.load_episode(p1)
    assert back.meta == meta and back.steps == 5 and back.true_goal == 1
    for k, v in arrays.items():
        np.testing.assert_array_equal(back.arrays[k], np.asarray(v, recording.SCHEMA[k][0]), err_msg=k)
        assert back.arrays[k].dtype == np.dtype(recording.SCHEMA[k][0])
    # Two writers racing for the same number: the second takes the next free name.
    before = p1.read_bytes()
    monkeypatch.setattr(recording, "next_number", lambda d: 1)
    p3 = recording.save_episode(tmp_path, {**meta, "episode": 3}, arrays)
    assert p3.name == "episode_00003.npz" and p1.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode_00001.npz", "episode_00002.npz", "episode_00003.npz"]
    # Invalid episodes are refused before anything is written.
    with pytest.raises(ValueError, match="outcome='won'"):
        recording.save_episode(tmp_path, {**meta, "outcome": "won"}, arrays)
    with pytest.raises(ValueError, match="human_action has a norm above 1"):
        recording.save_episode(tmp_path, meta, {**arrays, "human_action": np.ones((5, 2))})
    assert len(list(tmp_path.iterdir())) == 3


def test_a_session_removes_a_killed_recordings_temp_file_at_its_start(loaded, tmp_path):
    """An episode a kill left half-written (`.episode.PID.N.tmp`) goes when the next session
    starts; one of a session still recording into the folder, and the episodes, stay."""
    import os
    import subprocess
    import sys

    from arbjax import errors

    rec = errors.claim_output_folder(tmp_path / "rec", "arbjax.teleop", "--record-dir")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid no process has now
    names = [f".episode.{dead.pid}.140211.tmp", f".episode.{os.getpid()}.77.tmp", "episode_00001.npz"]
    for name in names:
        (rec / name).write_bytes(b"x")
    session = make_session(loaded, tmp_path)
    assert session.record_dir == rec
    assert sorted(p.name for p in rec.iterdir()) == sorted([errors.MARKER, *names[1:]])
    session.stop()


def _rewrite(path, **changes):
    with np.load(path) as z:
        entries = {k: z[k] for k in z.files}
    entries.update(changes)
    with open(path, "wb") as f:
        np.savez(f, **entries)


def test_recording_corruption_is_detected(tmp_path):
    meta, arrays = synthetic_episode()
    good = recording.save_episode(tmp_path, meta, arrays)

    def copy(name):
        p = tmp_path / name
        shutil.copy(good, p)
        return p

    edited = copy("edited.npz")  # an array changed, the old checksum kept
    _rewrite(edited, human_action=np.zeros((5, 2), np.float32))
    with pytest.raises(ValueError, match="sha256 mismatch"):
        recording.load_episode(edited)
    truncated = copy("truncated.npz")
    truncated.write_bytes(good.read_bytes()[:300])
    with pytest.raises(ValueError, match="truncated.npz: not a readable episode file"):
        recording.load_episode(truncated)
    flipped = copy("flipped.npz")
    raw = bytearray(good.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    flipped.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="flipped.npz"):
        recording.load_episode(flipped)
    newer = copy("newer.npz")
    _rewrite(newer, version=np.asarray(2, np.int64))
    with pytest.raises(ValueError, match="version 2, expected 1"):
        recording.load_episode(newer)
    foreign = copy("foreign.npz")
    _rewrite(foreign, format=np.asarray("something-else"))
    with pytest.raises(ValueError, match="format 'something-else'"):
        recording.load_episode(foreign)
    with pytest.raises(ValueError, match="no recorded episodes"):
        recording.load_evaluation_set(tmp_path / "empty", 80, 0.1, 0.15)
    # A text file under an episode's name, a look-alike name, a file where the folder should be.
    text = tmp_path / "odd" / "episode_00001.npz"
    text.parent.mkdir()
    text.write_text("not an archive")
    with pytest.raises(ValueError, match=r"episode_00001.npz: not a readable episode file \(not an .npz archive\)$"):
        recording.load_episode(text)
    text.rename(text.with_name("episode_1.npz"))
    assert recording.no_episodes(text.parent) == ("no recorded episodes (episode_00001.npz, ...) there; episode_1.npz "
                                                  "not named as the recorder names them")
    assert recording.no_episodes(good) == "is a file, not a folder of recorded episodes"
    with pytest.raises(ValueError, match="episode_length=80"):
        recording.load_evaluation_set(tmp_path, 60, 0.1, 0.15)


# ------------------------------------------------------------------ the session
def test_the_measured_rate_is_the_inverse_of_the_mean_tick_interval(loaded, tmp_path, monkeypatch):
    """Ticks 80 ms and 20 ms apart in turn (a late wake-up, then a short wait to keep the
    schedule) run at 20 Hz: the frame says 20, not the 31 that an average of 1 / dt reads."""
    from arbjax.teleop import session as session_lib

    session = make_session(loaded, tmp_path)
    clock = iter(np.cumsum([0.0] + [0.08, 0.02] * 40))
    monkeypatch.setattr(session_lib.time, "monotonic", lambda: float(next(clock)))
    for _ in range(81):
        session.tick()
    monkeypatch.undo()
    assert frame(session)["measured_hz"] == pytest.approx(20.0, abs=1.0)  # a moving average: 20.65 on a short tick


def test_session_records_an_episode_and_replays_it(loaded, run, tmp_path):
    """Direct and Combined episodes driven by hand; their replay under the same method
    (`evaluate --recorded`) retraces the recorded path."""
    session = make_session(loaded, tmp_path, method="direct", assign_goals=True)
    f = frame(session)
    assert f["phase"] == "ready" and f["goal_source"] == "assigned" and f["step"] == 0
    for _ in range(3):  # no input: the episode waits
        session.tick()
    assert frame(session)["phase"] == "ready"
    end = drive_episode(session)
    assert end["outcome"] == "success", end["outcome"]  # straight at the goal (collisions don't stop it)
    session.post({"type": "method", "method": "combined"})
    session.tick()  # the outcome pause is 0: a new scene, now with Combined assistance
    f = frame(session)
    assert f["phase"] == "ready" and f["method"] == "combined" and f["episode"] == 2
    end2 = drive_episode(session)
    session.flush()
    files = recording.episode_files(session.record_dir)
    assert len(files) == 2
    ep = recording.load_episode(files[0])
    assert ep.meta["method"] == "direct" and ep.meta["outcome"] == "success"
    assert ep.true_goal == end["goal"] and ep.steps == end["step"]
    np.testing.assert_allclose(ep.arrays["gripper_pos"][-1], end["gripper"], atol=1e-4)
    assert np.linalg.norm(ep.arrays["gripper_pos"][-1] - ep.arrays["goal_pos"][ep.true_goal]) < 0.03
    assert recording.load_episode(files[1]).meta["outcome"] == end2["outcome"]

    # `python -m arbjax.evaluate --recorded`: every recording under every method and seed.
    assert evaluate.main(["--run", str(run), "--recorded", str(session.record_dir)]) == 0
    rows = tables.read_csv(run / "eval" / "recorded_sound.csv")
    assert [(r["user"], r["method"]) for r in rows] == [("recorded", m) for m in methods_lib.METHODS]
    assert "Recorded human" in (run / "eval" / "recorded_sound.md").read_text()
    per_file = tables.read_csv(run / "eval" / "recorded_episodes.csv")
    assert [(r["live_method"], r["live_outcome"]) for r in per_file] == [("direct", "success"), ("combined", end2["outcome"])]
    with np.load(run / "eval" / "recorded_episodes.npz") as z:
        methods, next_pos, alive, success = list(z["methods"]), z["trace_next_pos"], z["trace_alive"], z["stats_success"]
    assert success.shape == (1, len(methods_lib.METHODS), 1, 2)
    for e, f in enumerate(files):  # each recording under its own method: the same path and outcome
        rec = recording.load_episode(f)
        mi = methods.index(rec.meta["method"])
        live = alive[0, mi, 0, e] > 0
        assert live.sum() == rec.steps
        np.testing.assert_allclose(next_pos[0, mi, 0, e][live], rec.arrays["gripper_pos"][1:], atol=1e-4)
        assert success[0, mi, 0, e] == (rec.meta["outcome"] == "success")


def test_cli_rejects_bad_input_by_name(run, tmp_path, capsys):
    assert teleop_cli.main(["--run", str(tmp_path / "nope")]) == 2
    assert f"--run={tmp_path / 'nope'}: no such folder" in capsys.readouterr().err
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(run / "config.json", bare / "config.json")
    assert teleop_cli.main(["--run", str(bare)]) == 2
    assert "no finished checkpoint" in capsys.readouterr().err
    (tmp_path / "notrun").mkdir()
    assert teleop_cli.main(["--run", str(tmp_path / "notrun")]) == 2
    assert "no config.json" in capsys.readouterr().err
    for argv, message in ((["--rate", "5"], "--rate=5.0"), (["--port", "70000"], "--port=70000"),
                          (["--actor-seed", "x"], "--actor-seed='x'"), (["--input-timeout", "0"], "--input-timeout=0.0"),
                          (["--input-timeout", "0.05"], "--input-timeout=0.05"),
                          (["--allow-host", ""], "--allow-host='': not a host name"),
                          (["--allow-host", "::1"], "--allow-host='::1': not a host name or address (without a port; an IPv6")):
        assert teleop_cli.main(["--run", str(run)] + argv) == 2
        assert message in capsys.readouterr().err
    assert evaluate.main(["--run", str(run), "--recorded", str(tmp_path / "notrun")]) == 2
    assert "no recorded episodes" in capsys.readouterr().err



def test_cli_on_a_full_disk_exits_1_as_every_command_does(run, tmp_path, monkeypatch, capsys):
    """A full disk while the recordings' folder is made is `errors.run_cli`'s one line and exit
    status 1, not a usage error's 2."""
    import errno

    from arbjax.teleop import server

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "rec"))

    monkeypatch.setattr(server, "Session", full)
    assert teleop_cli.main(["--run", str(run), "--record-dir", str(tmp_path / "rec")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {tmp_path / 'rec'}: no space left on the device (what was written before stays; free "
                   "some and run the command again, a training with --resume)"], err


# ------------------------------------------------------------------ the HTTP front
def request(srv, method, path, body=None, headers=None):
    host, port = srv.server_address[:2]
    conn = http.client.HTTPConnection(host, port, timeout=5)
    h = {"Host": f"127.0.0.1:{port}", **(headers or {})}
    if body is not None:
        h.setdefault("Content-Type", "application/json")
    conn.request(method, path, body=body, headers=h)
    r = conn.getresponse()
    data = r.read() if path != "/events" else None
    out = r.status, dict(r.getheaders()), data
    conn.close()
    return out


def claim(srv, token=None):
    """(token, driver's client) of a `claim` message over HTTP; token None if someone else drives."""
    status, _, body = request(srv, "POST", "/api", b'{"type": "claim"}', {"X-Arbjax-Session": token} if token else {})
    assert status == 200
    reply = json.loads(body)
    return reply["token"], reply["driver"]


def read_events(srv, count):
    """The first `count` frames of `GET /events`, read off a raw socket."""
    sock = socket.create_connection(srv.server_address[:2], timeout=5)
    sock.sendall(f"GET /events HTTP/1.1\r\nHost: 127.0.0.1:{srv.server_address[1]}\r\n\r\n".encode())
    buf = b""
    while b"\r\n\r\n" not in buf:
        buf += sock.recv(65536)
    head, buf = buf.split(b"\r\n\r\n", 1)
    assert head.startswith(b"HTTP/1.1 200") and b"text/event-stream" in head
    frames = []
    while len(frames) < count:
        *events, buf = (buf + sock.recv(65536)).split(b"\n\n")
        frames += [json.loads(e[len(b"data: "):]) for e in events if e.startswith(b"data: ")]
    sock.close()
    return frames


def drive_until_running(session, action, timeout=10.0):
    """Sends `action` each tick until the ticking session runs an episode with it; its frame.

    Polled, not slept: on a loaded machine the tick thread may lag past the input timeout."""
    deadline, seq = time.monotonic() + timeout, -1
    while time.monotonic() < deadline:
        session.post({"type": "input", "action": action})
        seq, data = session.wait_frame(seq, 0.2)
        f = json.loads(data)
        if f["phase"] == "running" and np.allclose(f["human_action"], action, atol=1e-6):
            return f
    raise AssertionError(f"no running episode after {timeout} s: {f['phase']=}, {f['goal']=}")


def test_http_front_checks_origin_validates_and_never_stalls(loaded, tmp_path):
    session = make_session(loaded, tmp_path, port=0, method="direct")
    srv, thread = server.serve_in_thread(session)
    port = srv.server_address[1]
    try:
        status, headers, page = request(srv, "GET", "/")
        assert status == 200 and b"<canvas" in page and "default-src 'none'" in headers["Content-Security-Policy"]
        assert request(srv, "GET", "/", headers={"Host": f"localhost:{port}"})[0] == 200
        assert request(srv, "GET", "/", headers={"Host": f"LocalHost:{port}"})[0] == 200  # case-insensitive
        # Other origins and other host names are refused.
        status, _, body = request(srv, "GET", "/state", headers={"Origin": "http://evil.example"})
        assert status == 403 and "Origin 'http://evil.example' refused" in json.loads(body)["error"]
        status, _, body = request(srv, "POST", "/api", b'{"type": "goal", "goal": 1}',
                                  {"Origin": f"http://127.0.0.1:{port + 1}"})
        assert status == 403
        status, _, body = request(srv, "GET", "/", headers={"Host": f"evil.example:{port}"})
        assert status == 403 and "Host 'evil.example:" in json.loads(body)["error"]
        time.sleep(0.2)
        assert json.loads(request(srv, "GET", "/state")[2])["goal"] is None  # the refused message did nothing
        # Bad messages: 400 with the reason; wrong content type 415; unknown paths 404.
        status, _, body = request(srv, "POST", "/api", b'{"type": "input", "action": [2, 0]}',
                                  {"Origin": f"http://127.0.0.1:{port}"})
        assert status == 400 and json.loads(body) == {"ok": False, "error": "action[0]=2.0 outside [-1, 1]"}
        assert request(srv, "POST", "/api", b"{}", {"Content-Type": "text/plain"})[0] == 415
        assert request(srv, "GET", "/nothing")[0] == 404
        status, _, body = request(srv, "POST", "/api", b'{"type": "goal", "goal": 1}',
                                  {"Origin": f"http://127.0.0.1:{port}"})
        assert status == 403 and json.loads(body)["driving"] is False  # claim first
        token = claim(srv)[0]
        status, _, body = request(srv, "POST", "/api", b'{"type": "goal", "goal": 1}',
                                  {"Origin": f"http://127.0.0.1:{port}", "X-Arbjax-Session": token})
        assert status == 200 and json.loads(body) == {"ok": True}

        # A client that connects to the stream and never reads, and one that hangs up at once.
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
        stalled.connect(srv.server_address[:2])
        stalled.sendall(f"GET /events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
        gone = socket.create_connection(srv.server_address[:2])
        gone.sendall(f"GET /events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
        gone.close()
        t0, ticks0 = time.monotonic(), session.ticks
        frames = read_events(srv, 25)
        time.sleep(1.0)
        elapsed, ticks = time.monotonic() - t0, session.ticks - ticks0
        assert ticks >= 0.7 * 20 * elapsed, (ticks, elapsed)  # 20 Hz, undisturbed by the stalled client
        assert [f["tick"] for f in frames] == sorted(f["tick"] for f in frames) and frames[-1]["tick"] > frames[0]["tick"]
        assert frames[-1]["goal"] == 1 and frames[-1]["goal_source"] == "chosen"
        assert frames[-1]["rejected"] >= 1 and frames[-1]["errors"] == 0
        assert 15 < frames[-1]["measured_hz"] < 25
        stalled.close()
        # A person who stops sending (tab closed with a key held) stops driving.
        drive_until_running(session, [1.0, 0.0])
        time.sleep(0.8)  # past the 0.5 s input timeout
        assert frame(session)["human_action"] == [0.0, 0.0]
    finally:
        srv.shutdown()
        session.stop()
        srv.server_close()
        thread.join(timeout=5)
    session.flush()
    # The episode in progress at shutdown is recorded as aborted.
    (path,) = recording.episode_files(session.record_dir)
    assert recording.load_episode(path).meta["outcome"] == "aborted"


def test_evaluation_set_leaves_out_aborted_episodes_and_checks_goals(tmp_path):
    meta, arrays = synthetic_episode()
    recording.save_episode(tmp_path, {**meta, "outcome": "aborted"}, arrays)
    with pytest.raises(ValueError, match="all 1 recorded episodes were aborted"):
        recording.load_evaluation_set(tmp_path, 80, 0.1, 0.15)
    recording.save_episode(tmp_path, {**meta, "episode": 2}, arrays)
    kept = recording.load_evaluation_set(tmp_path, 80, 0.1, 0.15, num_goals=3)
    assert kept.outcomes == (meta["outcome"],) and kept.files[0].endswith("episode_00002.npz")
    both = recording.load_evaluation_set(tmp_path, 80, 0.1, 0.15, include_aborted=True)
    assert sorted(both.outcomes) == sorted(["aborted", meta["outcome"]])
    with pytest.raises(ValueError, match="recorded with 3 goals, this run's environment has 4"):
        recording.load_evaluation_set(tmp_path, 80, 0.1, 0.15, num_goals=4)


def test_frames_with_non_finite_numbers_are_sent_as_null():
    frame = {"a": float("nan"), "b": [1.0, float("inf"), {"c": -float("inf")}], "d": "x", "e": 2}
    assert server.finite(frame) == {"a": None, "b": [1.0, None, {"c": None}], "d": "x", "e": 2}


def test_one_driver_per_session_and_recordings_name_the_client(loaded, tmp_path):
    """The first client to claim drives; a second one watches, and its inputs, method switches
    and aborts are refused with 403; the recording names the driver."""
    session = make_session(loaded, tmp_path, port=0, method="direct", assign_goals=True)
    srv, thread = server.serve_in_thread(session)
    try:
        token_a, client_a = claim(srv)
        token_b, driver = claim(srv)
        assert token_a and token_b is None and driver == client_a
        assert claim(srv, token_a) == (token_a, client_a)  # the driver keeps its session
        for body in (b'{"type": "input", "action": [1, 0]}', b'{"type": "abort"}', b'{"type": "method", "method": "blend"}'):
            status, _, reply = request(srv, "POST", "/api", body)
            assert status == 403 and "someone else is driving" in json.loads(reply)["error"]
            status, _, reply = request(srv, "POST", "/api", body, {"X-Arbjax-Session": "forged-token-value"})
            assert status == 403
        for _ in range(10):
            status, _, _ = request(srv, "POST", "/api", b'{"type": "input", "action": [1, 0]}',
                                   {"X-Arbjax-Session": token_a})
            assert status == 200
            time.sleep(0.05)
        f = frame(session)
        assert f["driver"] == client_a and f["driver_active"] and f["phase"] == "running" and f["method"] == "direct"
    finally:
        srv.shutdown()
        session.stop()
        srv.server_close()
        thread.join(timeout=5)
    session.flush()
    (path,) = recording.episode_files(session.record_dir)
    meta = recording.load_episode(path).meta
    assert meta["input_clients"] == [client_a]
    assert {"type": "driver", "client": client_a} in [{k: e[k] for k in ("type", "client")} for e in meta["events"]]


def test_http_front_bounds_hostile_clients(loaded, tmp_path, capsys):
    """Numbers too long for a float, a non-ASCII Content-Length, drip-fed headers and live views
    that stopped reading: each is refused or dropped within seconds, and the page still loads."""
    session = make_session(loaded, tmp_path, port=0, method="direct")
    srv, thread = server.serve_in_thread(session)
    host, port = srv.server_address[:2]
    try:
        token = claim(srv)[0]
        auth = {"X-Arbjax-Session": token}
        status, _, body = request(srv, "POST", "/api", b'{"type": "input", "action": [1' + b"0" * 309 + b', 0]}', auth)
        assert status == 400 and "310 digits" in json.loads(body)["error"]
        raw = socket.create_connection((host, port), timeout=5)
        raw.sendall(f"POST /api HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
                    "Content-Length: \u00b2\r\n\r\n".encode())
        assert raw.recv(200).startswith(b"HTTP/1.1 400")  # h11: a Content-Length of digits only
        raw.close()
        # Framing (RFC 9112 section 6): each of these is one 400, then the connection closes, and
        # nothing after it is read as a second request.
        smuggled = b"GET / HTTP/1.1\r\nHost: 127.0.0.1:%d\r\n\r\n" % port
        post = b"POST /api HTTP/1.1\r\nHost: 127.0.0.1:%d\r\nContent-Type: application/json\r\n" % port
        claim_body = b'{"type": "claim"}'
        for framing_head in (b"Content-Length: 17\r\nContent-Length: 60\r\n",  # conflicting
                             b"Content-Length: 17\r\nContent-Length: 17\r\n",  # repeated
                             b"Content-Length: 17, 17\r\n",
                             b"Content-Length: 17\r\nTransfer-Encoding: chunked\r\n",
                             b"Transfer-Encoding: chunked\r\n",
                             b"X-Pad: \n\r\nContent-Length: 17\r\n",  # a bare LF that ends the head early
                             b"Content-Length: 17\n",  # a line ended by a bare LF
                             b"X-Pad: a\rContent-Length: 17\r\n",  # a bare CR
                             b"X-Pad: a\r\n b\r\nContent-Length: 17\r\n",  # a field folded onto the next line
                             b"Content-Length:\r\n 17\r\n",  # Content-Length itself folded
                             b"Content-Length: 17\r\n\tX-Pad: a\r\n"):  # folded with a tab
            raw = socket.create_connection((host, port), timeout=5)
            raw.sendall(post + framing_head + b"\r\n" + claim_body + smuggled)
            reply = b""
            while chunk := raw.recv(65536):
                reply += chunk
            raw.close()
            assert reply.startswith(b"HTTP/1.1 400") and reply.count(b"HTTP/1.1 ") == 1, (framing_head, reply)
        # A slow head, then a slow body: one deadline, from the connection's start, covers both.
        t0 = time.monotonic()
        slow = socket.create_connection((host, port), timeout=10)
        slow_head = post + b"Content-Length: 17\r\n\r\n"
        for i in range(0, len(slow_head), len(slow_head) // 8 + 1):  # the head over 2 s
            slow.sendall(slow_head[i:i + len(slow_head) // 8 + 1])
            time.sleep(0.25)
        while time.monotonic() - t0 < server.REQUEST_DEADLINE_S + 3 and _is_open(slow):
            try:
                slow.sendall(b" ")  # a body byte every 0.2 s
            except OSError:
                break
            time.sleep(0.2)
        assert server.REQUEST_DEADLINE_S - 0.5 < time.monotonic() - t0 < server.REQUEST_DEADLINE_S + 1.2
        slow.close()
        # Drip-fed headers: more than MAX_PENDING of them; the oldest go, the page still loads,
        # and every one is cut by the header deadline.
        drips = []
        for _ in range(server.MAX_PENDING + 8):
            d = socket.create_connection((host, port), timeout=10)
            d.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1")
            drips.append(d)
        time.sleep(0.3)
        assert srv.connections <= server.MAX_PENDING + 4
        assert request(srv, "GET", "/")[0] == 200
        time.sleep(server.REQUEST_DEADLINE_S + 1.0)
        for d in drips:
            try:
                assert d.recv(100) == b""  # closed by the server
            except ConnectionResetError:
                pass
            d.close()
        # Live views that never read hold every slot; once stuck they give way to a new reader.
        stalled = []
        for _ in range(server.MAX_STREAMS):
            st = socket.socket()
            st.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
            st.connect((host, port))
            st.sendall(f"GET /events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
            stalled.append(st)
        time.sleep(0.5)
        assert srv.streams == server.MAX_STREAMS
        assert request(srv, "GET", "/events")[0] == 503  # every reader healthy so far: no slot
        deadline = time.monotonic() + 15
        while True:
            try:
                frames = read_events(srv, 2)
                break
            except AssertionError:  # 503 while no slot is stuck yet
                assert time.monotonic() < deadline, "no live-view slot was reclaimed"
                time.sleep(0.5)
        assert len(frames) == 2
        for st in stalled:
            st.close()
    finally:
        srv.shutdown()
        session.stop()
        srv.server_close()
        thread.join(timeout=5)
    assert "Traceback" not in capsys.readouterr().err


def _is_open(sock) -> bool:
    """Whether the server has not closed `sock` (nothing to read yet, and no end of stream)."""
    sock.setblocking(False)
    try:
        return sock.recv(1, socket.MSG_PEEK) != b""
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        sock.setblocking(True)


def test_http_front_caps_the_connections_of_one_client(loaded, tmp_path, monkeypatch):
    """One client address holds at most MAX_PER_CLIENT connections: past it, its newcomer takes
    the slot of its own oldest unfinished request, and another client's requests are not cut."""
    from arbjax.teleop import bounds

    monkeypatch.setattr(bounds, "MAX_PER_CLIENT", 4)
    session = make_session(loaded, tmp_path, port=0, method="direct")
    srv, thread = server.serve_in_thread(session)
    port = srv.server_address[1]
    head = (b"POST /api HTTP/1.1\r\nHost: 127.0.0.1:%d\r\nContent-Type: application/json\r\n"
            b"Content-Length: 17\r\n\r\n{" % port)

    def slow_request(source):
        sock = socket.socket()
        sock.settimeout(5)
        sock.bind((source, 0))
        sock.connect(("127.0.0.1", port))
        sock.sendall(head)
        time.sleep(0.05)  # accepted in this order
        return sock

    try:
        other = [slow_request("127.0.0.3") for _ in range(2)]
        flood = [slow_request("127.0.0.2") for _ in range(10)]
        time.sleep(0.5)
        assert [_is_open(s) for s in flood] == [False] * 6 + [True] * 4
        assert all(_is_open(s) for s in other)  # not cut for the other client's flood
        for sock in (other[0], flood[-1]):
            sock.sendall(b'"type": "claim"}')
            assert sock.recv(200).startswith(b"HTTP/1.1 200")
        for sock in other + flood:
            sock.close()
    finally:
        srv.shutdown()
        session.stop()
        srv.server_close()
        thread.join(timeout=5)


def test_the_printed_url_carries_any_token_and_the_seed_is_checked():
    """The URL the server prints held the token unquoted: a "+" read back as a space, "&" and
    "#" cut it short, so the page refused its own link (403). And a --seed past int64 passed the
    config's checks, to fail after the run's compile."""
    import urllib.parse

    for token in ("abcd+efgh", "ab&cd#ef%41", "plain-token-1"):
        config = server.TeleopConfig(access_token=token).validate()
        srv = server.TeleopServer(("127.0.0.1", 0), types.SimpleNamespace(config=config))  # bound, never served
        try:
            assert urllib.parse.parse_qs(urllib.parse.urlsplit(srv.url).query)["token"] == [token], srv.url
        finally:
            srv.server_close()
    with pytest.raises(ValueError, match=r"seed=18446744073709551616: must be an integer in \[-2\*\*63, 2\*\*63\)"):
        server.TeleopConfig(seed=2**64).validate()
    server.TeleopConfig(seed=2**63 - 1).validate()


def test_access_token_beyond_loopback(loaded, tmp_path):
    session = make_session(loaded, tmp_path, port=0, method="direct", access_token="correct-horse-battery")
    srv, thread = server.serve_in_thread(session)
    try:
        assert srv.url.endswith("/?token=correct-horse-battery")
        assert request(srv, "GET", "/")[0] == 403
        assert request(srv, "GET", "/?token=wrong-horse-battery")[0] == 403
        assert request(srv, "GET", "/?token=correct-horse-battery")[0] == 200
        status, _, body = request(srv, "POST", "/api", b'{"type": "claim"}', {"X-Arbjax-Access": "correct-horse-battery"})
        assert status == 200 and json.loads(body)["driving"]
    finally:
        srv.shutdown()
        session.stop()
        srv.server_close()
        thread.join(timeout=5)
    untokened = types.SimpleNamespace(config=server.TeleopConfig(host="0.0.0.0"))
    wide = server.TeleopServer(("0.0.0.0", 0), untokened)  # bound, never served
    assert wide.access_token and len(wide.access_token) >= 24  # beyond loopback: one is made
    wide.server_close()


def _exchange(address, data: bytes) -> bytes:
    """Sends `data` on a fresh connection and reads until the server closes it."""
    sock = socket.create_connection(address, timeout=10)
    try:
        sock.sendall(data)
        sock.shutdown(socket.SHUT_WR)
        reply = b""
        while chunk := sock.recv(65536):
            reply += chunk
    except (ConnectionResetError, BrokenPipeError):
        pass
    finally:
        sock.close()
    return reply


def test_http_front_answers_generated_requests_once_and_never_fails(loaded, tmp_path, capsys):
    """Generated requests (methods, paths, Host, Origin, framing fields, bodies of the protocol's
    shape or not) over a real server: each gets exactly one response, never a 5xx (503 only for
    load, which there is none of here), and the server prints no traceback. The bulk of the
    framing's inputs are tests/test_properties.py's, without sockets."""
    import datetime

    from hypothesis import given, settings
    from hypothesis import strategies as st

    session = make_session(loaded, tmp_path, port=0, method="direct")
    srv, thread = server.serve_in_thread(session)
    address = srv.server_address[:2]
    port = address[1]
    hosts = st.sampled_from([f"127.0.0.1:{port}", f"localhost:{port}", "evil.example", "", f"127.0.0.1:{port}, x"])
    fields = st.lists(st.tuples(st.sampled_from(["Origin", "Content-Type", "Content-Length", "Transfer-Encoding",
                                                 "X-Arbjax-Session", "Host"]),
                                st.sampled_from([f"http://127.0.0.1:{port}", "http://evil.example", "application/json",
                                                 "text/plain", "17", "0", "chunked", "abc", "5, 5", ""])), max_size=3)
    bodies = st.one_of(st.binary(max_size=64), st.sampled_from(
        [b'{"type": "claim"}', b'{"type": "input", "action": [1, 0]}', b'{"type": "goal", "goal": 9}',
         b'{"type": "method", "method": "blend"}', b'{"type": "abort"}', b'{"type": "input", "action": [NaN, 0]}']))

    @settings(max_examples=2000, deadline=datetime.timedelta(seconds=1), database=None)
    @given(st.sampled_from(["GET", "POST", "OPTIONS", "DELETE"]), st.sampled_from(["/", "/state", "/api", "/x", "/api?a=1"]),
           hosts, fields, bodies, st.booleans())
    def check(method, path, host, extra, body, with_length):
        head = f"{method} {path} HTTP/1.1\r\nHost: {host}\r\n" + "".join(f"{k}: {v}\r\n" for k, v in extra)
        if with_length:
            head += f"Content-Length: {len(body)}\r\n"
        reply = _exchange(address, head.encode("latin-1") + b"\r\n" + body)
        assert reply.count(b"HTTP/1.1 ") == 1, reply[:300]
        status = int(reply.split(b" ", 2)[1])
        assert status < 500 or status == 503, reply[:300]

    try:
        check()
    finally:
        srv.shutdown()
        session.stop()
        srv.server_close()
        thread.join(timeout=5)
    err = capsys.readouterr().err
    assert "Traceback" not in err, err[-3000:]


def test_a_port_in_use_is_told_before_the_run_is_loaded(tmp_path, capsys):
    """The port was bound only after the run's load and the step's compile, so a port in use
    was told seconds to minutes late; it is now told first (here the run does not even exist)."""
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    try:
        port = taken.getsockname()[1]
        assert teleop_cli.main(["--run", str(tmp_path / "no-run"), "--port", str(port)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"error: --host=127.0.0.1 --port={port}: cannot listen there"), err
    finally:
        taken.close()
