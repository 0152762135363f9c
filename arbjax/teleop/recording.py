"""Recorded teleoperation episodes: one `.npz` file per episode, versioned and checksummed.

The format (version 1) is documented in `docs/teleop.md`. In short, every file holds

- `format` = "arbjax-teleop-episode", `version` = 1, `meta` (a JSON object: method, true goal,
  outcome, timings, where the actors came from), the scene (`goal_pos`, `obstacle_pos`,
  `obstacle_radius`, `start_pos`), per step t < T the person's and the executed actions, the
  sub-policies, scores and decision-point verdicts the arbitration saw, the events, and per
  state t <= T the gripper position and joint angles;
- `sha256`: the SHA-256 of every other entry in a canonical order (name, dtype, shape, bytes),
  so a damaged or edited file is refused by `load_episode` with the reason.

Files are written atomically (a temporary file in the same folder, fsync, then a hard link to
the final name, which never replaces a file already there), so a crash leaves either the whole
episode or nothing, and episodes already written are never lost. Impure (file I/O).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import pathlib
import re
import sys
import zipfile
from typing import Any

import numpy as np

from arbjax.errors import json_loads
from arbjax.task.methods import METHODS

FORMAT = "arbjax-teleop-episode"
VERSION = 1
OUTCOMES = ("success", "timeout", "aborted")
GOAL_SOURCES = ("chosen", "assigned")
FILE_PATTERN = re.compile(r"^episode_(\d{5,})\.npz$")

# name -> (dtype, shape); T: steps, T1: T + 1 states, G: goals.
SCHEMA: dict[str, tuple[str, tuple[str | int, ...]]] = {
    "goal_pos": ("float32", ("G", 2)),
    "obstacle_pos": ("float32", (2,)),
    "obstacle_radius": ("float32", ()),
    "start_pos": ("float32", (2,)),
    "human_action": ("float32", ("T", 2)),
    "executed_action": ("float32", ("T", 2)),
    "sub_actions": ("float32", ("T", "G", 2)),
    "scores": ("float32", ("T", "G")),
    "multimodal": ("bool", ("T",)),
    "method": ("int32", ("T",)),
    "collision": ("float32", ("T",)),
    "boundary": ("float32", ("T",)),
    "reward": ("float32", ("T",)),
    "input_age_s": ("float32", ("T",)),
    "wall_time_s": ("float64", ("T",)),
    "gripper_pos": ("float32", ("T1", 2)),
    "qpos": ("float32", ("T1", 7)),
}
META_FIELDS: dict[str, type | tuple[type, ...]] = {
    "method": str, "true_goal": int, "goal_source": str, "outcome": str, "steps": int,
    "collision_steps": int, "episode": int, "seed": int, "rate_hz": (int, float),
    "started_at": str, "duration_s": (int, float), "run": str, "checkpoint": str,
    "actor_seeds": dict, "episode_length": int, "dt": (int, float), "max_speed": (int, float),
}


@dataclasses.dataclass(frozen=True)
class Episode:
    """One recorded episode: `meta` (the JSON object) and `arrays` (SCHEMA's entries)."""

    meta: dict[str, Any]
    arrays: dict[str, np.ndarray]

    @property
    def steps(self) -> int:
        return int(self.arrays["human_action"].shape[0])

    @property
    def true_goal(self) -> int:
        return int(self.meta["true_goal"])


def checksum(entries: dict[str, np.ndarray]) -> str:
    """SHA-256 over (name, dtype, shape, C-order bytes) of each entry, names sorted."""
    h = hashlib.sha256()
    for name in sorted(entries):
        a = np.ascontiguousarray(entries[name])
        h.update(name.encode())
        h.update(b"\0" + a.dtype.str.encode() + b"\0" + repr(a.shape).encode() + b"\0")
        h.update(a.tobytes())
    return h.hexdigest()


def _dims(arrays: dict[str, np.ndarray]) -> dict[str, int]:
    t = arrays["human_action"].shape[0] if np.ndim(arrays.get("human_action")) == 2 else -1
    g = arrays["goal_pos"].shape[0] if np.ndim(arrays.get("goal_pos")) == 2 else -1
    return {"T": t, "T1": t + 1, "G": g}


def validate(meta: dict[str, Any], arrays: dict[str, np.ndarray], where: str = "episode") -> None:
    """Raises ValueError naming the first entry that breaks the format (schema, ranges, meta)."""
    missing = sorted(set(SCHEMA) - set(arrays))
    extra = sorted(set(arrays) - set(SCHEMA))
    if missing or extra:
        raise ValueError(f"{where}: entries missing {missing} / unexpected {extra}")
    dims = _dims(arrays)
    for name, (dtype, shape) in SCHEMA.items():
        a = arrays[name]
        want = tuple(dims[d] if isinstance(d, str) else d for d in shape)
        if a.dtype != np.dtype(dtype) or a.shape != want:
            raise ValueError(f"{where}: {name} is {a.dtype}{list(a.shape)}, expected {dtype}{list(want)}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: {name} holds non-finite values")
    if dims["T"] < 1:
        raise ValueError(f"{where}: no steps (human_action is empty)")
    for name, kind in META_FIELDS.items():
        if name not in meta:
            raise ValueError(f"{where}: meta lacks {name!r}")
        v = meta[name]
        if isinstance(v, bool) or not isinstance(v, kind):
            raise ValueError(f"{where}: meta {name}={v!r} is not {kind}")
    if meta["method"] not in METHODS:
        raise ValueError(f"{where}: meta method={meta['method']!r}, expected one of {METHODS}")
    if meta["outcome"] not in OUTCOMES:
        raise ValueError(f"{where}: meta outcome={meta['outcome']!r}, expected one of {OUTCOMES}")
    if meta["goal_source"] not in GOAL_SOURCES:
        raise ValueError(f"{where}: meta goal_source={meta['goal_source']!r}, expected one of {GOAL_SOURCES}")
    if not 0 <= meta["true_goal"] < dims["G"]:
        raise ValueError(f"{where}: meta true_goal={meta['true_goal']!r} outside [0, {dims['G']})")
    if meta["steps"] != dims["T"]:
        raise ValueError(f"{where}: meta steps={meta['steps']!r} but {dims['T']} steps recorded")
    if np.any(np.sum(arrays["human_action"].astype(np.float64) ** 2, -1) > 1 + 1e-5):
        raise ValueError(f"{where}: human_action has a norm above 1 (actions are normalised)")
    if np.any((arrays["method"] < 0) | (arrays["method"] >= len(METHODS))):
        raise ValueError(f"{where}: method ids outside [0, {len(METHODS)})")


def save_episode(directory: str | os.PathLike, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> pathlib.Path:
    """Validates and writes one episode as `directory/episode_NNNNN.npz` (next free number).

    The file appears whole or not at all, and an existing file is never replaced.

    Returns:
      The path written.
    """
    directory = pathlib.Path(directory)
    arrays = {k: np.asarray(v, dtype=SCHEMA[k][0]) if k in SCHEMA else np.asarray(v) for k, v in arrays.items()}
    validate(meta, arrays, str(directory))
    entries = {"format": np.asarray(FORMAT), "version": np.asarray(VERSION, np.int64),
               "meta": np.asarray(json.dumps(meta, sort_keys=True)), **arrays}
    entries["sha256"] = np.asarray(checksum(entries))
    directory.mkdir(parents=True, exist_ok=True)
    tmp = directory / f".episode.{os.getpid()}.{id(entries)}.tmp"
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **entries)
            f.flush()
            os.fsync(f.fileno())
        number = next_number(directory)
        while True:
            final = directory / f"episode_{number:05d}.npz"
            try:
                os.link(tmp, final)  # fails if the name is taken: never overwrites
                break
            except FileExistsError:
                number += 1
            except OSError:  # no hard links here: reserve the name exclusively, then replace it
                try:
                    os.close(os.open(final, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
                except FileExistsError:
                    number += 1
                    continue
                os.replace(tmp, final)
                break
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_dir(directory)
    return final


def _fsync_dir(directory: pathlib.Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def next_number(directory: str | os.PathLike) -> int:
    """1 + the largest episode number in `directory` (1 when there is none)."""
    numbers = [int(m.group(1)) for p in pathlib.Path(directory).glob("episode_*.npz")
               if (m := FILE_PATTERN.match(p.name))]
    return max(numbers, default=0) + 1


def load_episode(path: str | os.PathLike) -> Episode:
    """Reads one episode file, checking format, version, checksum and schema.

    Raises:
      ValueError: naming the file and what is wrong with it.
    """
    path = pathlib.Path(path)
    if path.is_file() and not zipfile.is_zipfile(path):  # else numpy reads it as a pickle it refuses
        raise ValueError(f"{path}: not a readable episode file (not an .npz archive)")
    try:
        with np.load(path, allow_pickle=False) as z:
            entries = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as err:
        raise ValueError(f"{path}: not a readable episode file ({type(err).__name__}: {err})") from err
    fmt = entries.pop("format", None)
    if fmt is None or fmt.shape != () or str(fmt) != FORMAT:
        raise ValueError(f"{path}: format {None if fmt is None else str(fmt)!r}, expected {FORMAT!r}")
    version = entries.get("version")
    if version is None or version.shape != () or version.dtype.kind not in "iu" or int(version) != VERSION:
        raise ValueError(f"{path}: version {None if version is None else version.tolist()!r}, expected {VERSION}")
    digest = entries.pop("sha256", None)
    if digest is None or digest.shape != ():
        raise ValueError(f"{path}: no sha256 entry")
    entries["format"] = fmt
    actual = checksum(entries)
    if str(digest) != actual:
        raise ValueError(f"{path}: sha256 mismatch (stored {str(digest)[:12]}..., content {actual[:12]}...): "
                         "the file is damaged or was edited")
    del entries["format"], entries["version"]
    try:
        meta = json_loads(str(entries.pop("meta")))
    except (KeyError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: meta is missing or not JSON ({err})") from err
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: meta is not a JSON object")
    validate(meta, entries, str(path))
    return Episode(meta=meta, arrays=entries)


def episode_files(directory: str | os.PathLike) -> list[pathlib.Path]:
    """The episode files of a folder, in episode-number order."""
    directory = pathlib.Path(directory)
    return sorted((p for p in directory.glob("episode_*.npz") if FILE_PATTERN.match(p.name)),
                  key=lambda p: int(FILE_PATTERN.match(p.name).group(1)))


def no_episodes(directory: str | os.PathLike) -> str:
    """Why `directory` has no episode files: not a folder, or none named as the recorder names
    them (episode_00001.npz), with the look-alikes it holds."""
    directory = pathlib.Path(directory)
    if directory.exists() and not directory.is_dir():
        return "is a file, not a folder of recorded episodes"
    odd = sorted(p.name for p in directory.glob("episode_*.npz") if not FILE_PATTERN.match(p.name))
    shown = f"; {', '.join(odd[:3])}{' ...' if len(odd) > 3 else ''} not named as the recorder names them" if odd else ""
    return f"no recorded episodes (episode_00001.npz, ...) there{shown}"


@dataclasses.dataclass(frozen=True)
class EvaluationSet:
    """Recorded episodes stacked for a vmapped evaluation (E episodes, H = episode length).

    Human actions are padded to H by repeating each episode's last action (`users.recorded_action`).
    """

    files: tuple[str, ...]
    goal_pos: np.ndarray  # (E, G, 2) float32
    obstacle_pos: np.ndarray  # (E, 2)
    obstacle_radius: np.ndarray  # (E,)
    start_pos: np.ndarray  # (E, 2)
    true_goal: np.ndarray  # (E,) int32
    human_action: np.ndarray  # (E, H, 2) float32
    length: np.ndarray  # (E,) int32, recorded steps
    methods: tuple[str, ...]  # the method each episode was driven with
    outcomes: tuple[str, ...]


def load_evaluation_set(directory: str | os.PathLike, episode_length: int, dt: float, max_speed: float,
                        num_goals: int | None = None, include_aborted: bool = False) -> EvaluationSet:
    """The episodes of a folder as one `EvaluationSet`.

    Episodes the person abandoned (outcome "aborted") are left out unless `include_aborted`:
    their recorded actions stop before the person's intent played out.

    Raises:
      ValueError: the folder holds no (kept) episode, every episode is damaged (a damaged one
        among intact ones is skipped, with a warning naming it), or one was recorded in an environment with another episode length, control period, top speed or goal count.
    """
    directory = pathlib.Path(directory)
    files = episode_files(directory)
    if not files:
        raise ValueError(f"{directory}: {no_episodes(directory)}")
    loaded, damaged = [], []
    for p in files:  # one damaged file costs its episode, not the evaluation
        try:
            loaded.append((p, load_episode(p)))
        except ValueError as err:
            damaged.append(str(err))
    for err in damaged:
        print(f"warning: skipped a damaged recording: {err}", file=sys.stderr)
    if not loaded:
        raise ValueError(f"{directory}: every recorded episode is damaged (the first: {damaged[0]})")
    kept = [(p, e) for p, e in loaded if include_aborted or e.meta.get("outcome") != "aborted"]
    if not kept:
        raise ValueError(f"{directory}: all {len(loaded)} recorded episodes were aborted (include_aborted "
                         "keeps them)")
    files, eps = [p for p, _ in kept], [e for _, e in kept]
    for p, e in zip(files, eps):
        goals = np.shape(e.arrays["goal_pos"])[0]
        if num_goals is not None and goals != num_goals:
            raise ValueError(f"{p}: recorded with {goals} goals, this run's environment has {num_goals}")
        for name, want in (("episode_length", episode_length), ("dt", dt), ("max_speed", max_speed)):
            if not math.isclose(float(e.meta[name]), float(want), rel_tol=1e-6):
                raise ValueError(f"{p}: recorded with {name}={e.meta[name]!r}, this run's environment has {want!r}")
        if e.steps > episode_length:
            raise ValueError(f"{p}: {e.steps} steps, more than the episode length {episode_length}")
    def pad(a):
        return np.concatenate([a, np.repeat(a[-1:], episode_length - a.shape[0], 0)])
    return EvaluationSet(
        files=tuple(str(p) for p in files),
        goal_pos=np.stack([e.arrays["goal_pos"] for e in eps]),
        obstacle_pos=np.stack([e.arrays["obstacle_pos"] for e in eps]),
        obstacle_radius=np.stack([e.arrays["obstacle_radius"] for e in eps]),
        start_pos=np.stack([e.arrays["start_pos"] for e in eps]),
        true_goal=np.asarray([e.true_goal for e in eps], np.int32),
        human_action=np.stack([pad(e.arrays["human_action"]) for e in eps]),
        length=np.asarray([e.steps for e in eps], np.int32),
        methods=tuple(e.meta["method"] for e in eps),
        outcomes=tuple(e.meta["outcome"] for e in eps),
    )
