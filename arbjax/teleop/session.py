"""A teleoperation session: a run's actors, the compiled step, and the fixed-rate tick thread.

Impure (threads, files). `Session` takes a trained run's actors (`actors.load_run`) and the
human-in-the-loop step compiled once and warmed up (`actors.CompiledStep`), then ticks on its own
thread at `rate_hz`: each tick takes the latest input (a person's action older than
`input_timeout_s` counts as zero, so a client that vanished with a key held does not drive
on), runs one compiled call (arbitration + environment step + sub-policies + intent +
decision-point test + the page's view), appends the step to the episode's record and publishes
one JSON frame. Clients never run on this thread: they only post messages (queued, applied at
the next tick) and read frames. One client drives (`claim`); the others watch.

Finished episodes go to a writer thread that saves them (`recording.save_episode`), so file
I/O does not delay a tick either.
"""

from __future__ import annotations

import datetime
import hmac
import json
import math
import pathlib
import queue
import secrets
import sys
import threading
import time
import traceback
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from arbjax.errors import claim_output_folder, only_files
from arbjax.task.methods import METHOD_LABELS
from arbjax.teleop import core, protocol, recording
from arbjax.teleop.actors import CompiledStep, LoadedRun
from arbjax.teleop.config import TeleopConfig, is_loopback  # noqa: F401 - re-exported beside Session
from arbjax.teleop.protocol import NotDriving, client_id, finite, rounded

# A --record-dir of an arbjax older than the output markers holds only episodes (`arbjax.errors`).
RECORDINGS = only_files(("episode_*.npz",))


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
        # Made and marked before a person's first episode, not at its save; a kill's temp files go.
        claim_output_folder(self.record_dir, "arbjax.teleop", "--record-dir", RECORDINGS)
        self.compiled = CompiledStep(run) if compiled is None else compiled
        self._reset, self._step = self.compiled.reset, self.compiled.step
        self.compile_s = self.compiled.compile_s
        self._key_scene, self._key_goal = jax.random.split(jax.random.PRNGKey(self.config.seed))
        self._capsule_radius = rounded(run.env.arm.capsule_radius)
        self._draw_goal(0)

        self._lock = threading.Lock()
        self._frame_cond = threading.Condition()
        self._pending: list[dict[str, Any]] = []
        self._driver_token: str | None = None
        self._driver: str | None = None  # client_id of the driver
        self._driver_seen = -math.inf
        self._input_client: str | None = None
        self._input = np.zeros(2, np.float32)
        self._input_time: float | None = None
        self._method = self.config.method
        self._next_method = self.config.method
        self._stop = threading.Event()
        self._writes: queue.Queue = queue.Queue()
        self._threads: list[threading.Thread] = []
        self.ticks = 0
        self.late_ticks = 0
        self.errors = 0
        self.last_error: str | None = None
        self.rejected = 0
        self.recordings: list[str] = []
        self._mean_dt = 0.0  # moving average of the tick interval (s); the measured rate is its inverse
        self._last_tick_t: float | None = None
        self._seq = 0
        self._frame = b"{}"
        self.episode = 0
        self._new_episode(time.monotonic())
        self._publish(time.monotonic())

    # ---------------------------------------------------------------- client side (any thread)
    def claim(self, token: str | None) -> tuple[str | None, str | None]:
        """(token, client) of the driver if the caller may drive, else (None, the driver's client).

        The caller keeps driving with its own `token`; a new token is issued when nobody drives
        or the driver has sent nothing for `driver_idle_s` (a closed tab).
        """
        now = time.monotonic()
        with self._lock:
            if self._holds(token):
                self._driver_seen = now
                return token, self._driver
            if self._driver_token is not None and now - self._driver_seen <= self.config.driver_idle_s:
                return None, self._driver
            self._driver_token = secrets.token_urlsafe(18)
            self._driver = client_id(self._driver_token)
            self._driver_seen = now
            self._pending.append({"type": "driver", "client": self._driver})
            return self._driver_token, self._driver

    def _holds(self, token: str | None) -> bool:
        return (token is not None and self._driver_token is not None
                and hmac.compare_digest(token.encode(), self._driver_token.encode()))

    def post(self, message: dict[str, Any], token: str | None = None, local: bool = True) -> None:
        """Queues a validated message (`parse_message`) for the next tick; never blocks on it.

        `local`: the caller is this process (tests, scripts), which drives as it likes; a client
        over HTTP (`local=False`) must hold the driver `token` (`claim`), else `NotDriving`.
        """
        now = time.monotonic()
        with self._lock:
            if not local:
                if not self._holds(token):
                    raise NotDriving(f"someone else is driving (client {self._driver}); this page watches"
                                     if self._driver else "claim the session first ({\"type\": \"claim\"})")
                self._driver_seen = now
            client = self._driver if not local else "local"
            if message["type"] == "input":
                self._input = np.asarray(message["action"], np.float32)
                self._input_time = now
                self._input_client = client
            else:
                self._pending.append({**message, "client": client})

    def wait_frame(self, after: int, timeout: float) -> tuple[int, bytes]:
        """The newest frame once its number exceeds `after` (or the current one on timeout)."""
        with self._frame_cond:
            self._frame_cond.wait_for(lambda: self._seq > after or self._stop.is_set(), timeout)
            return self._seq, self._frame

    def count_rejected(self) -> None:
        with self._lock:
            self.rejected += 1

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
            if dt > 0:  # the mean interval: a mean of 1 / dt reads high where intervals vary
                self._mean_dt = dt if self._mean_dt == 0 else 0.9 * self._mean_dt + 0.1 * dt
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
            rec["client"] = self._input_client if fresh else None
            self._steps.append(rec)
            if rec["done"] > 0:
                self._finish("success" if rec["terminated"] > 0 else "timeout", now)
        elif self._phase == "ended" and now - self._ended_t >= self.config.end_pause_s:
            self._new_episode(now)

    def _apply(self, msg: dict[str, Any], now: float) -> None:
        kind = msg["type"]
        event = {"step": len(self._steps), "type": kind, "client": msg.get("client")}
        event.update({k: msg[k] for k in ("method", "goal") if k in msg})
        self._events.append(event)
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
        self._events: list[dict[str, Any]] = []  # control messages and driver changes, with the client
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
            # Who drove: the clients whose inputs the steps used (in order of first use), and
            # every control message and driver change with its client and step.
            "input_clients": list(dict.fromkeys(st["client"] for st in steps if st["client"] is not None)),
            "events": list(self._events),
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
            data = json.dumps(finite(frame), allow_nan=False, separators=(",", ":")).encode()
        with self._frame_cond:
            self._seq += 1
            self._frame = data
            self._frame_cond.notify_all()

    def frame(self, now: float) -> dict[str, Any]:
        """What the page shows, as plain JSON values (the frame schema of docs/teleop.md)."""
        v, steps = self._view, self._steps
        with self._lock:
            age = None if self._input_time is None else now - self._input_time
            recordings = len(self.recordings)
            driver, driver_seen = self._driver, self._driver_seen
            last_file = pathlib.Path(self.recordings[-1]).name if self.recordings else None
        return {
            "tick": self.ticks, "phase": self._phase, "episode": self.episode,
            "method": self._method, "next_method": self._next_method, "outcome": self._outcome,
            "methods": [{"id": m, "label": METHOD_LABELS[m]} for m in self.run.methods],
            "goal": self._goal, "goal_source": self._goal_source, "assign_goals": self.config.assign_goals,
            **protocol.task_frame(v, steps, self._start_pos, self._scene, self.env_config, self._capsule_radius),
            "rate_hz": self.config.rate_hz, "measured_hz": round(1.0 / self._mean_dt, 2) if self._mean_dt else 0.0,
            "late_ticks": self.late_ticks, "input_age_s": None if age is None else round(age, 3),
            "driver": driver, "driver_active": driver is not None and now - driver_seen <= self.config.driver_idle_s,
            "recordings": recordings, "last_recording": last_file, "errors": self.errors,
            "last_error": self.last_error, "rejected": self.rejected,
        }
