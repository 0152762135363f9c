"""The teleoperation server: a fixed-rate simulation thread and a standard-library HTTP front.

Impure throughout (threads, sockets, files). Pieces:

- `Session` loads a trained run's actors, compiles the human-in-the-loop step (`core`) once and
  warms it up, then ticks on its own thread at `rate_hz`: each tick takes the latest input (a
  person's action older than `input_timeout_s` counts as zero, so a client that vanished with
  a key held does not drive on), runs one compiled call (arbitration + environment step +
  sub-policies + intent + decision-point test + the page's view), appends the step to the
  episode's record and publishes one JSON frame. Clients never run on this thread: they only
  post messages (queued, applied at the next tick) and read frames.
- `make_server` serves the page (`GET /`), a Server-Sent-Events stream of frames (`GET
  /events`), the latest frame (`GET /state`) and messages (`POST /api`) with one thread per
  connection (`ThreadingHTTPServer`). Each stream thread sends the newest frame when it can and
  skips the ones it missed; a stalled client's writes time out on its own thread and it is
  dropped, so the simulation never waits on a socket.
- Every request must carry a `Host` this server answers to, and an `Origin` (if any) of this
  server; others get 403. Messages are validated by `parse_message` (400 with the reason).
- Finished episodes go to a writer thread that saves them (`recording.save_episode`), so file
  I/O does not delay a tick either.
"""

from __future__ import annotations

import dataclasses
import datetime
import http.server
import importlib.resources
import ipaddress
import json
import math
import pathlib
import queue
import socket
import sys
import threading
import time
import traceback
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from arbjax import arbitration
from arbjax import runs
from arbjax.methods import LEARNED, METHOD_LABELS, METHODS
from arbjax.program import Program
from arbjax.teleop import core, recording

MAX_BODY_BYTES = 1024
MAX_STREAMS = 16
MESSAGE_TYPES = ("input", "goal", "method", "abort")
# Browsers' idle Server-Sent-Events connections get a comment line this often.
KEEPALIVE_S = 10.0


class MessageError(ValueError):
    """A client message that breaks the protocol; the text is sent back as the reason."""


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MessageError(f"{name}={value!r} is not a number")
    if not math.isfinite(value):
        raise MessageError(f"{name}={value!r} is not finite")
    return float(value)


def _reject_constant(name: str):
    raise MessageError(f"{name} is not a number JSON allows")


def parse_message(body: bytes, num_goals: int, methods: tuple[str, ...]) -> dict[str, Any]:
    """Validates one client message (the JSON body of `POST /api`). Pure.

    Messages:
      `{"type": "input", "action": [x, y]}`: the person's action, normalised, robot frame (x
        away from the robot, y to its left); each component a finite number in [-1, 1] (the
        norm is clipped to 1 by the step).
      `{"type": "goal", "goal": k | null}`: the goal the person picked (0 <= k < G) for the
        coming episode, or null to have one assigned.
      `{"type": "method", "method": name}`: one of `methods`.
      `{"type": "abort"}`: end the episode now (recorded as "aborted") and draw a new scene.

    Returns:
      The message as a dict (`action` as a float list).

    Raises:
      MessageError: naming the bad field and value.
    """
    if len(body) > MAX_BODY_BYTES:
        raise MessageError(f"message of {len(body)} bytes, more than {MAX_BODY_BYTES}")
    try:
        msg = json.loads(body.decode("utf-8"), parse_constant=_reject_constant)
    except UnicodeDecodeError as err:
        raise MessageError(f"message is not UTF-8 ({err})") from err
    except json.JSONDecodeError as err:
        raise MessageError(f"message is not JSON ({err})") from err
    if not isinstance(msg, dict):
        raise MessageError(f"message is a JSON {type(msg).__name__}, expected an object")
    kind = msg.get("type")
    if kind not in MESSAGE_TYPES:
        raise MessageError(f"type={kind!r}: expected one of {MESSAGE_TYPES}")
    allowed = {"input": {"type", "action"}, "goal": {"type", "goal"}, "method": {"type", "method"},
               "abort": {"type"}}[kind]
    unknown = sorted(set(msg) - allowed)
    if unknown:
        raise MessageError(f"{kind} message: unexpected fields {unknown}")
    missing = sorted(allowed - set(msg))
    if missing:
        raise MessageError(f"{kind} message: missing fields {missing}")
    if kind == "input":
        action = msg["action"]
        if not isinstance(action, list) or len(action) != 2:
            raise MessageError(f"action={action!r}: expected a list of 2 numbers")
        values = [_number(v, f"action[{i}]") for i, v in enumerate(action)]
        for i, v in enumerate(values):
            if not -1.0 <= v <= 1.0:
                raise MessageError(f"action[{i}]={v!r} outside [-1, 1]")
        return {"type": "input", "action": values}
    if kind == "goal":
        goal = msg["goal"]
        if goal is not None and (isinstance(goal, bool) or not isinstance(goal, int) or not 0 <= goal < num_goals):
            raise MessageError(f"goal={goal!r}: expected an integer in [0, {num_goals}) or null")
        return {"type": "goal", "goal": goal}
    if kind == "method":
        if msg["method"] not in methods:
            raise MessageError(f"method={msg['method']!r}: expected one of {methods}")
        return {"type": "method", "method": msg["method"]}
    return {"type": "abort"}


# ------------------------------------------------------------------ the session
@dataclasses.dataclass(frozen=True)
class TeleopConfig:
    """Settings of a teleoperation session (the CLI's options)."""

    host: str = "127.0.0.1"
    port: int = 8765
    rate_hz: float = 20.0  # ticks per second; one environment step per tick
    method: str = "combined"  # assistance method at the start
    seed: int = 0  # scenes of episode e come from fold_in(PRNGKey(seed), e)
    assign_goals: bool = False  # the page assigns every goal (else the person picks one)
    record_dir: str | None = None  # default: <run>/teleop
    actor_seed: str = "best"  # trained seed whose actors assist: "best" or an index
    input_timeout_s: float = 0.5  # older input counts as no input (zero action)
    end_pause_s: float = 1.5  # the outcome stays on screen this long before the next scene
    allow_hosts: tuple[str, ...] = ()  # further names the server answers to (when not loopback)

    def validate(self) -> TeleopConfig:
        if not isinstance(self.port, int) or isinstance(self.port, bool) or not 0 <= self.port <= 65535:
            raise ValueError(f"--port={self.port!r}: must be an integer in [0, 65535] (0: any free port)")
        if not (isinstance(self.rate_hz, (int, float)) and math.isfinite(self.rate_hz) and 20 <= self.rate_hz <= 120):
            raise ValueError(f"--rate={self.rate_hz!r}: must be in [20, 120] ticks per second")
        if self.method not in METHODS:
            raise ValueError(f"--method={self.method!r}: choose from {METHODS}")
        if not (math.isfinite(self.input_timeout_s) and 0.1 <= self.input_timeout_s <= 10):
            # The page sends input every 50 ms; a shorter timeout would drop a held key.
            raise ValueError(f"--input-timeout={self.input_timeout_s!r}: must be in [0.1, 10] seconds")
        if not (math.isfinite(self.end_pause_s) and 0 <= self.end_pause_s <= 60):
            raise ValueError(f"end_pause_s={self.end_pause_s!r}: must be in [0, 60] seconds")
        if self.actor_seed != "best" and not (self.actor_seed.isdigit()):
            raise ValueError(f"--actor-seed={self.actor_seed!r}: 'best' or a seed index >= 0")
        if not self.host or any(c.isspace() for c in self.host):
            raise ValueError(f"--host={self.host!r}: not a host name or address")
        return self


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


@dataclasses.dataclass(frozen=True)
class LoadedRun:
    """A run's environment, sub-policy and assisting actors (Combined, Environment reward)."""

    run_dir: pathlib.Path
    checkpoint: pathlib.Path
    env: Any
    policy: Any
    actor_params: Any  # leaves (2, ...): [combined, env]
    methods: tuple[str, ...]  # the methods this run can assist with
    actor_seeds: dict[str, int]
    intent_config: Any = None  # the run's predictor (None: arbjax.intent's defaults)
    actor_input: str = "paper"  # the run's actor (arbitration.ACTOR_INPUTS)
    vonmises_config: Any = None  # the run's decision-point test (None: arbjax.vonmises' defaults)


def load_run(run_dir: str | pathlib.Path, actor_seed: str = "best") -> LoadedRun:
    """Loads a training run's actors as `evaluate` does (config.json, latest finished checkpoint).

    Raises:
      ValueError: the folder is not a run, has no finished checkpoint, or the seed is out of range.
    """
    run_dir = pathlib.Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"--run={run_dir}: no such folder")
    try:
        config = runs.read_config(run_dir)
    except ValueError as err:
        raise ValueError(f"--run={run_dir}: {err}") from None
    if not runs.checkpoints(run_dir):
        raise ValueError(f"--run={run_dir}: no finished checkpoint in {run_dir / 'checkpoints'}")
    program = Program(config)
    state, done, checkpoint = runs.restore_latest(run_dir, program.state_shape())
    seeds = {}
    for v in config.variants:
        if actor_seed == "best":
            seeds[v] = runs.best_seeds(run_dir, (v,), config.seeds, upto=done)[v]
        else:
            seeds[v] = int(actor_seed)
            if seeds[v] >= config.seeds:
                raise ValueError(f"--actor-seed={actor_seed}: the run has {config.seeds} seeds")
    index = {v: config.variants.index(v) * config.seeds + seeds[v] for v in config.variants}
    pair = [index.get(v, index[config.variants[0]]) for v in ("combined", "env")]
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[jnp.asarray(pair)], state.actor_params)
    methods = tuple(m for m in METHODS if m in config.variants or m not in LEARNED)
    task = program.arbitration_env(arbitration.EVAL_USERS)
    return LoadedRun(run_dir=run_dir, checkpoint=checkpoint, env=program.env, policy=program.policy,
                     actor_params=params, methods=methods, actor_seeds=seeds, intent_config=task.intent_config,
                     actor_input=task.actor_input, vonmises_config=task.vonmises_config)


def _r(x, digits=4):
    """Rounded plain-Python copy of an array for the JSON frames."""
    return np.round(np.asarray(x, np.float64), digits).tolist()


class CompiledStep:
    """A run's reset and tick, jitted once and warmed up (sessions of the run can share it).

    `reset(key, goal) -> (state, view)`; `step(actor_params, state, action, method) -> (state,
    record, view)`: the whole tick, one compiled call.
    """

    def __init__(self, run: LoadedRun):
        task = core.make(run.env, run.policy, run.intent_config, run.vonmises_config, actor_input=run.actor_input)

        def reset_fn(key, goal):
            state = task.reset(key, goal)
            return state, task.view(state)

        def tick_fn(params, state, action, method):
            nxt, rec = task.step(params, state, action, method)
            return nxt, rec, task.view(nxt)

        self.reset = jax.jit(reset_fn)
        self.step = jax.jit(tick_fn)
        t0 = time.perf_counter()
        state, _ = self.reset(jax.random.PRNGKey(0), jnp.int32(0))
        jax.block_until_ready(self.step(run.actor_params, state, jnp.zeros(2, jnp.float32), jnp.int32(0)))
        self.compile_s = time.perf_counter() - t0


class Session:
    """One teleoperation session: the compiled step, the tick thread and the episode records.

    Impure. `start()` launches the tick thread and the writer thread; `stop()` ends them (an
    episode in progress is recorded as "aborted"). HTTP threads call `post` and `wait_frame`
    only. `tick()` runs one tick on the caller's thread (tests drive a session with it).
    """

    def __init__(self, run: LoadedRun, config: TeleopConfig | None = None, compiled: CompiledStep | None = None):
        self.config = (TeleopConfig() if config is None else config).validate()
        if self.config.method not in run.methods:
            raise ValueError(f"--method={self.config.method!r}: this run assists with {run.methods}")
        self.run = run
        self.env_config = run.env.config
        self.num_goals = self.env_config.num_goals
        self.record_dir = pathlib.Path(self.config.record_dir or (run.run_dir / "teleop"))
        self.compiled = CompiledStep(run) if compiled is None else compiled
        self._reset, self._step = self.compiled.reset, self.compiled.step
        self.compile_s = self.compiled.compile_s
        self._key_scene, self._key_goal = jax.random.split(jax.random.PRNGKey(self.config.seed))
        self._capsule_radius = _r(run.env.arm.capsule_radius)
        self._draw_goal(0)

        self._lock = threading.Lock()
        self._frame_cond = threading.Condition()
        self._pending: list[dict[str, Any]] = []
        self._input = np.zeros(2, np.float32)
        self._input_time: float | None = None
        self._method = self.config.method
        self._next_method = self.config.method
        self._stop = threading.Event()
        self._writes: queue.Queue = queue.Queue()
        self._threads: list[threading.Thread] = []
        self._streams = 0
        self.ticks = 0
        self.late_ticks = 0
        self.errors = 0
        self.last_error: str | None = None
        self.rejected = 0
        self.recordings: list[str] = []
        self._measured_hz = 0.0
        self._last_tick_t: float | None = None
        self._seq = 0
        self._frame = b"{}"
        self.episode = 0
        self._new_episode(time.monotonic())
        self._publish(time.monotonic())

    # ---------------------------------------------------------------- client side (any thread)
    def post(self, message: dict[str, Any]) -> None:
        """Queues a validated message (`parse_message`) for the next tick; never blocks on it."""
        now = time.monotonic()
        with self._lock:
            if message["type"] == "input":
                self._input = np.asarray(message["action"], np.float32)
                self._input_time = now
            else:
                self._pending.append(message)

    def wait_frame(self, after: int, timeout: float) -> tuple[int, bytes]:
        """The newest frame once its number exceeds `after` (or the current one on timeout)."""
        with self._frame_cond:
            self._frame_cond.wait_for(lambda: self._seq > after or self._stop.is_set(), timeout)
            return self._seq, self._frame

    def count_rejected(self) -> None:
        with self._lock:
            self.rejected += 1

    def open_stream(self) -> bool:
        with self._lock:
            if self._streams >= MAX_STREAMS:
                return False
            self._streams += 1
            return True

    def close_stream(self) -> None:
        with self._lock:
            self._streams -= 1

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    # ---------------------------------------------------------------- threads
    def start(self) -> None:
        for target, name in ((self._loop, "teleop-tick"), (self._writer, "teleop-writer")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        """Stops ticking, records an episode in progress as aborted, flushes the writer."""
        self._stop.set()
        for t in self._threads[:1]:
            t.join(timeout=5)
        ticking = any(t.is_alive() for t in self._threads[:1])
        if self._phase == "running" and self._steps and not ticking:  # never beside a live tick
            self._finish("aborted", time.monotonic())
        if len(self._threads) > 1:
            self._writes.put(None)
            self._threads[1].join(timeout=30)
        else:
            self.flush()
        with self._frame_cond:
            self._frame_cond.notify_all()

    def _loop(self) -> None:
        period = 1.0 / self.config.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception as err:  # never end the loop: the page shows the error, ticking goes on
                self.errors += 1
                self.last_error = f"{type(err).__name__}: {err}"
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0:  # late: run the next tick now, never a burst to catch up
                self.late_ticks += 1
                next_t = time.monotonic()
            else:
                self._stop.wait(delay)

    def _writer(self) -> None:
        while True:
            item = self._writes.get()
            try:
                if item is None:
                    return
                self._save(*item)
            finally:
                self._writes.task_done()

    def _save(self, meta, arrays) -> None:
        try:
            path = recording.save_episode(self.record_dir, meta, arrays)
            with self._lock:
                self.recordings.append(str(path))
        except Exception as err:  # a failed write must not end the session
            self.last_error = f"recording failed: {err}"
            print(f"teleop: {self.last_error}", file=sys.stderr)

    def flush(self) -> None:
        """Waits until every finished episode is on disk (writes them here if no writer runs)."""
        if len(self._threads) > 1 and self._threads[1].is_alive():
            self._writes.join()
            return
        while True:
            try:
                item = self._writes.get_nowait()
            except queue.Empty:
                return
            if item is not None:
                self._save(*item)
            self._writes.task_done()

    # ---------------------------------------------------------------- the tick (tick thread)
    def tick(self) -> None:
        """One tick: apply queued messages, step if an episode runs, publish a frame."""
        now = time.monotonic()
        try:
            self._tick(now)
        except Exception as err:  # a bad tick is reported on the page; the loop goes on
            self.errors += 1
            self.last_error = f"{type(err).__name__}: {err}"
            if self.errors <= 3:  # not 20 tracebacks a second if it keeps failing
                traceback.print_exc()
        if self._last_tick_t is not None:
            dt = now - self._last_tick_t
            if dt > 0:
                self._measured_hz = 1.0 / dt if self._measured_hz == 0 else 0.9 * self._measured_hz + 0.1 / dt
        self._last_tick_t = now
        self.ticks += 1
        self._publish(now)

    def _tick(self, now: float) -> None:
        with self._lock:
            pending, self._pending = self._pending, []
            action = self._input.copy()
            age = math.inf if self._input_time is None else now - self._input_time
        for msg in pending:
            self._apply(msg, now)
        fresh = age <= self.config.input_timeout_s
        human = action if fresh else np.zeros(2, np.float32)
        if self._phase == "ready" and self._goal is not None and fresh and np.any(action != 0):
            self._phase = "running"
            self._t0 = now
            self._started_at = datetime.datetime.now(datetime.UTC)
        if self._phase == "running":
            method = core.method_index(self._method)
            state, rec, view = self._step(self.run.actor_params, self._state, jnp.asarray(human),
                                          jnp.int32(method))
            rec, view = jax.device_get((rec, view))
            self._state, self._view = state, view
            rec["input_age_s"] = np.float32(min(age, 1e3))
            rec["wall_time_s"] = now - self._t0
            rec["method"] = np.int32(method)
            self._steps.append(rec)
            if rec["done"] > 0:
                self._finish("success" if rec["terminated"] > 0 else "timeout", now)
        elif self._phase == "ended" and now - self._ended_t >= self.config.end_pause_s:
            self._new_episode(now)

    def _apply(self, msg: dict[str, Any], now: float) -> None:
        kind = msg["type"]
        if kind == "method":
            self._next_method = msg["method"]
            if self._phase != "running":  # a running episode keeps its method
                self._method = msg["method"]
        elif kind == "goal":
            if self._phase == "ready" and self._goal is None:
                if msg["goal"] is None:
                    self._set_goal(self._draw_goal(self.episode), "assigned")
                else:
                    self._set_goal(int(msg["goal"]), "chosen")
        elif kind == "abort":
            if self._phase == "running" and self._steps:
                self._finish("aborted", now)
            self._new_episode(now)

    def _draw_goal(self, episode: int) -> int:
        key = jax.random.fold_in(self._key_goal, episode)
        return int(jax.random.randint(key, (), 0, self.num_goals))

    def _set_goal(self, goal: int, source: str) -> None:
        self._goal, self._goal_source = goal, source
        # The same scene key: the same scene, now with the true goal the env terminates on.
        self._state, view = self._reset(self._scene_key, jnp.int32(goal))
        self._view = jax.device_get(view)
        self._start_qpos = np.asarray(self._state.base.data.qpos)

    def _new_episode(self, now: float) -> None:
        self.episode += 1
        self._method = self._next_method
        self._scene_key = jax.random.fold_in(self._key_scene, self.episode)
        self._goal, self._goal_source = None, None
        self._steps: list[dict[str, Any]] = []
        self._outcome: str | None = None
        self._phase = "ready"
        state, view = self._reset(self._scene_key, jnp.int32(0))
        self._state, self._view = state, jax.device_get(view)
        scene = state.base.info["scene"]
        self._scene = {k: np.asarray(getattr(scene, k)) for k in ("goal_pos", "obstacle_pos", "obstacle_radius",
                                                                  "start_pos")}
        self._start_pos = np.asarray(state.base.obs.gripper_pos)
        self._start_qpos = np.asarray(state.base.data.qpos)
        if self.config.assign_goals:
            self._set_goal(self._draw_goal(self.episode), "assigned")

    def _finish(self, outcome: str, now: float) -> None:
        steps = self._steps
        arrays = {
            **{k: v for k, v in self._scene.items()},
            "human_action": np.stack([s["user_action"] for s in steps]),
            "executed_action": np.stack([s["executed_action"] for s in steps]),
            "sub_actions": np.stack([s["sub_actions"] for s in steps]),
            "scores": np.stack([s["scores"] for s in steps]),
            "multimodal": np.stack([s["multimodal"] for s in steps]).astype(bool),
            "method": np.stack([s["method"] for s in steps]),
            "collision": np.stack([s["collision"] for s in steps]),
            "boundary": np.stack([s["boundary"] for s in steps]),
            "reward": np.stack([s["reward"] for s in steps]),
            "input_age_s": np.stack([s["input_age_s"] for s in steps]),
            "wall_time_s": np.asarray([s["wall_time_s"] for s in steps], np.float64),
            "gripper_pos": np.concatenate([self._start_pos[None], np.stack([s["gripper_pos"] for s in steps])]),
            "qpos": np.concatenate([self._start_qpos[None], np.stack([s["qpos"] for s in steps])]),
        }
        meta = {
            "method": self._method, "true_goal": int(self._goal), "goal_source": self._goal_source,
            "outcome": outcome, "steps": len(steps), "collision_steps": int(arrays["collision"].sum()),
            "episode": self.episode, "seed": self.config.seed, "rate_hz": float(self.config.rate_hz),
            "started_at": self._started_at.isoformat(timespec="seconds"),
            "duration_s": float(now - self._t0), "run": str(self.run.run_dir.resolve()),
            "checkpoint": self.run.checkpoint.name, "actor_seeds": dict(self.run.actor_seeds),
            "episode_length": self.env_config.episode_length, "dt": self.env_config.dt,
            "max_speed": self.env_config.max_speed, "input_timeout_s": self.config.input_timeout_s,
        }
        self._writes.put((meta, arrays))
        self._outcome = outcome
        self._phase = "ended"
        self._ended_t = now

    # ---------------------------------------------------------------- frames
    def _publish(self, now: float) -> None:
        frame = self.frame(now)
        try:
            data = json.dumps(frame, allow_nan=False, separators=(",", ":")).encode()
        except ValueError:  # a NaN or infinity somewhere: sent as null, and said on the page
            self.errors += 1
            self.last_error = "a frame held non-finite numbers (sent as null)"
            frame["error"] = self.last_error
            data = json.dumps(_finite(frame), allow_nan=False, separators=(",", ":")).encode()
        with self._frame_cond:
            self._seq += 1
            self._frame = data
            self._frame_cond.notify_all()

    def frame(self, now: float) -> dict[str, Any]:
        """What the page shows, as plain JSON values (the frame schema of docs/teleop.md)."""
        v, steps = self._view, self._steps
        last = steps[-1] if steps else None
        (x0, y0), (x1, y1) = self.env_config.workspace_bounds()
        path = [self._start_pos] + [s["gripper_pos"] for s in steps]
        with self._lock:
            age = None if self._input_time is None else now - self._input_time
            recordings = len(self.recordings)
            last_file = pathlib.Path(self.recordings[-1]).name if self.recordings else None
        return {
            "tick": self.ticks, "phase": self._phase, "episode": self.episode,
            "method": self._method, "next_method": self._next_method,
            "methods": [{"id": m, "label": METHOD_LABELS[m]} for m in self.run.methods],
            "goal": self._goal, "goal_source": self._goal_source, "assign_goals": self.config.assign_goals,
            "outcome": self._outcome,
            "step": len(steps), "episode_length": self.env_config.episode_length,
            "scene": {"goals": _r(self._scene["goal_pos"]), "obstacle": _r(self._scene["obstacle_pos"]),
                      "obstacle_radius": _r(self._scene["obstacle_radius"]), "start": _r(self._scene["start_pos"]),
                      "goal_radius": self.env_config.goal_radius, "goal_tolerance": self.env_config.goal_tolerance,
                      "workspace": [[x0, y0], [x1, y1]]},
            "arm": {"a": _r(v["capsule_a"]), "b": _r(v["capsule_b"]), "radius": self._capsule_radius},
            "gripper": _r(v["gripper_pos"]),
            "path": _r(np.stack(path)),
            "path_multimodal": [bool(s["multimodal"]) for s in steps],
            "sub_actions": _r(v["sub_actions"]), "scores": _r(v["scores"]),
            "predicted_goal": int(np.argmax(v["scores"])), "multimodal": bool(v["multimodal"]),
            "density": _r(v["density"]),
            "human_action": _r(last["user_action"]) if last else [0.0, 0.0],
            "executed_action": _r(last["executed_action"]) if last else [0.0, 0.0],
            "dist_to_human": _r(last["dist_to_human"]) if last else None,
            "dist_to_predicted": _r(last["dist_to_predicted"]) if last else None,
            "history": {"dist_to_human": [_r(s["dist_to_human"], 3) for s in steps],
                        "dist_to_predicted": [_r(s["dist_to_predicted"], 3) for s in steps]},
            "collision": bool(last["collision"] > 0) if last else False,
            "boundary": bool(last["boundary"] > 0) if last else False,
            "collision_steps": int(sum(float(s["collision"]) for s in steps)),
            "rate_hz": self.config.rate_hz, "measured_hz": round(self._measured_hz, 2),
            "late_ticks": self.late_ticks, "input_age_s": None if age is None else round(age, 3),
            "recordings": recordings, "last_recording": last_file, "errors": self.errors,
            "last_error": self.last_error, "rejected": self.rejected,
        }


# ------------------------------------------------------------------ HTTP
def page_html() -> bytes:
    """The single static page shipped in the package."""
    return (importlib.resources.files("arbjax.teleop") / "static" / "index.html").read_bytes()


_PAGE_CSP = ("default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; connect-src 'self'; "
             "img-src data:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")


def _finite(value: Any) -> Any:
    """`value` with every non-finite float replaced by None (JSON null)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


class TeleopServer(http.server.ThreadingHTTPServer):
    """`ThreadingHTTPServer` holding the session and the names it answers to."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, address, session: Session, allow_hosts: tuple[str, ...] = ()):
        host = address[0]
        self.address_family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
        super().__init__((host.strip("[]"), address[1]), Handler)
        self.session = session
        self.page = page_html()
        port = self.server_address[1]
        names = {host if ":" not in host or host.startswith("[") else f"[{host}]", *allow_hosts}
        if is_loopback(host):
            names |= {"localhost", "127.0.0.1", "[::1]"}
        names = {n.lower() for n in names}  # host names compare case-insensitively
        self.allowed_hosts = frozenset({f"{n}:{port}" for n in names} | ({*names} if port == 80 else set()))
        self.allowed_origins = frozenset(f"http://{h}" for h in self.allowed_hosts)

    @property
    def url(self) -> str:
        host = self.server_address[0]
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.server_address[1]}/"


class Handler(http.server.BaseHTTPRequestHandler):
    """Requests of the page; every one passes the Host and Origin check first."""

    server: TeleopServer
    protocol_version = "HTTP/1.1"
    timeout = 5.0  # socket timeout: a stalled client is dropped after this, on its own thread
    server_version = "arbjax-teleop"

    def log_message(self, format, *args):  # noqa: A002 - the base class's signature
        pass

    def _send(self, code: int, body: bytes, content_type: str, extra: dict[str, str] | None = None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _json(self, code: int, obj: dict[str, Any]) -> None:
        self._send(code, json.dumps(obj).encode(), "application/json")

    def _refuse(self, code: int, reason: str) -> None:
        if code == 400:
            self.server.session.count_rejected()
        self._json(code, {"ok": False, "error": reason})

    def _origin_ok(self) -> bool:
        host = self.headers.get("Host")
        if host is None or host.lower() not in self.server.allowed_hosts:
            self._refuse(403, f"Host {host!r} is not served here")
            return False
        origin = self.headers.get("Origin")
        if origin is not None and origin.lower() not in self.server.allowed_origins:
            self._refuse(403, f"Origin {origin!r} refused: only {sorted(self.server.allowed_origins)}")
            return False
        return True

    def do_GET(self):  # noqa: N802 - http.server's naming
        if not self._origin_ok():
            return
        path = self.path.split("?", 1)[0]
        if path in ("/", "/index.html"):
            self._send(200, self.server.page, "text/html; charset=utf-8", {"Content-Security-Policy": _PAGE_CSP})
        elif path == "/state":
            _, frame = self.server.session.wait_frame(-1, 0)
            self._send(200, frame, "application/json")
        elif path == "/events":
            self._events()
        else:
            self._refuse(404, f"no such page {path!r}")

    def do_POST(self):  # noqa: N802
        if not self._origin_ok():
            return
        if self.path.split("?", 1)[0] != "/api":
            self._refuse(404, f"no such endpoint {self.path!r}")
            return
        ctype = self.headers.get("Content-Type", "")
        if ctype.split(";")[0].strip().lower() != "application/json":
            self._refuse(415, f"Content-Type {ctype!r}: expected application/json")
            return
        length = self.headers.get("Content-Length")
        if length is None or not length.isdigit():
            self._refuse(411, f"Content-Length {length!r}: a length in bytes is required")
            return
        if int(length) > MAX_BODY_BYTES:
            self.close_connection = True
            self._refuse(413, f"message of {length} bytes, more than {MAX_BODY_BYTES}")
            return
        body = self.rfile.read(int(length))
        session = self.server.session
        try:
            msg = parse_message(body, session.num_goals, session.run.methods)
        except MessageError as err:
            self._refuse(400, str(err))
            return
        session.post(msg)
        self._json(200, {"ok": True})

    def do_OPTIONS(self):  # noqa: N802 - no cross-origin use: preflights are refused
        if self._origin_ok():
            self._refuse(405, "OPTIONS is not supported")

    def _events(self) -> None:
        session = self.server.session
        if not session.open_stream():
            self._refuse(503, f"more than {MAX_STREAMS} streams open")
            return
        try:
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.send_header("Connection", "close")
            self.end_headers()
            self.close_connection = True
            last, idle = 0, time.monotonic()
            while not session.stopping:
                seq, frame = session.wait_frame(last, timeout=1.0)
                if seq > last:
                    self.wfile.write(b"data: " + frame + b"\n\n")
                    last, idle = seq, time.monotonic()
                elif time.monotonic() - idle > KEEPALIVE_S:
                    self.wfile.write(b": keepalive\n\n")
                    idle = time.monotonic()
        except OSError:  # the client left or stalled past the socket timeout
            pass
        finally:
            session.close_stream()


def make_server(session: Session) -> TeleopServer:
    """Binds the HTTP server for a session (not yet serving: call `serve_forever`)."""
    cfg = session.config
    return TeleopServer((cfg.host, cfg.port), session, cfg.allow_hosts)


def serve_in_thread(session: Session) -> tuple[TeleopServer, threading.Thread]:
    """Starts the session and its server on background threads; returns them (for tests)."""
    server = make_server(session)
    session.start()
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.1}, daemon=True)
    thread.start()
    return server, thread
