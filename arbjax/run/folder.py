"""A run folder of `python -m arbjax.train` and every file in it, read and written in one place.

    RUN/.arbjax-output          the marker of a folder arbjax wrote (`arbjax.errors`)
    RUN/config.json             the run's `TrainConfig` (with the folder format's version)
    RUN/metrics.jsonl           one JSON line per (episode, seed, reward variant)
    RUN/checkpoints/NNNNNN/     orbax checkpoints after NNNNNN episodes (`DONE` marks a finished one)
    RUN/timings.json            seconds of the set-up and the training, summed over a resumed run's segments

The process that trains into a run folder holds a lock on it (`RunLock`, a `flock` of the
folder itself): a second trainer, resumed or `--overwrite`, is refused while it trains.

Writers leave a file whole or unchanged: `config.json` and a truncated `metrics.jsonl` go
through a temporary file and a rename, a checkpoint is written into `NNNNNN.partial` and
renamed, and metrics are appended one flushed, fsynced write per chunk. Readers accept what a
kill can leave: a partial last metrics line is dropped, and a damaged latest checkpoint is
reported and the one before it used (`restore_latest`). Damage they cannot recover from is a
`UsageError` naming the file.

Shared by the trainer (`arbjax.train`), the evaluation (`arbjax.evaluate`), the diagnostics
and the teleoperation page.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import pathlib
import shutil
import signal
import sys
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from arbjax import sharding
from arbjax.errors import UsageError, json_loads, marker, quiet_failed_restore, quiet_orbax_logs, write_atomic
from arbjax.run.config_file import (  # noqa: F401  (the run folder's files, read and written from here)
    RUN_VERSION,
    config_from_json,
    config_to_json,
    migrate,
    portable,
    read_config,
    write_config,
)
from arbjax.run.program import MAX_COUNT, TrainConfig

_FAULT_HITS: dict[str, int] = {}


def _fault_armed(name: str) -> bool:
    """Fault injection for the kill tests (tests/test_train.py): ARBJAX_FAULT=name@k in the
    environment arms the k-th time (default the first) the process reaches point `name`."""
    spec = os.environ.get("ARBJAX_FAULT", "")
    point, _, nth = spec.partition("@")
    if point != name:
        return False
    _FAULT_HITS[name] = _FAULT_HITS.get(name, 0) + 1
    return _FAULT_HITS[name] == int(nth or 1)


def _fault_point(name: str) -> None:
    """Kills the process with SIGKILL here, as a power cut or `kill -9` would, when armed."""
    if _fault_armed(name):
        os.kill(os.getpid(), signal.SIGKILL)


def read_timings(run_dir: pathlib.Path) -> dict[str, float] | None:
    """The run's `timings.json` (`setup_s`, `train_s`: seconds summed over the run's segments that
    reached their end; `segments`: how many; `env_steps`: all of the run's), or None where there is
    none; a damaged one is named on stderr and read as none (it holds no results)."""
    path = pathlib.Path(run_dir) / "timings.json"
    try:
        data = json_loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError, ValueError) as err:
        print(f"{path}: damaged ({err}); the run's earlier seconds are not counted", file=sys.stderr)
        return None
    ok = isinstance(data, dict) and all(
        isinstance(data.get(k), (int, float)) and not isinstance(data.get(k), bool) and data[k] >= 0
        for k in ("setup_s", "train_s")) and isinstance(data.get("segments", 1), int)
    if not ok:
        print(f"{path}: damaged (not a run's timings); the run's earlier seconds are not counted", file=sys.stderr)
        return None
    return data


def add_timings(before: dict[str, float] | None, segment: dict[str, float]) -> dict[str, float]:
    """A resumed run's timings: the segment's seconds added to the earlier segments' (`before`)."""
    if before is None:
        return {**segment, "segments": 1}
    return {"setup_s": before["setup_s"] + segment["setup_s"], "train_s": before["train_s"] + segment["train_s"],
            "segments": int(before.get("segments", 1)) + 1, "env_steps": segment["env_steps"]}


EVAL_FILES = ("table1_*", "episodes_sound.npz", "authority.png", "trajectories.png", "summary.json", "recorded_*")
"""What `arbjax.evaluate` writes into its folder (`RUN/eval` by default)."""
DIAGNOSTICS_FILES = ("diagnostics.json", "diagnostics.md", "diagnostics.png")
"""What `arbjax.diagnostics` writes into its folder (`RUN/diagnostics` by default)."""
RUN_ENTRIES = {**dict.fromkeys(("config.json", "metrics.jsonl", "checkpoints", "timings.json", "training_curves.png",
                                "training_curves.csv")),
               "eval": ("arbjax.evaluate", dict.fromkeys(EVAL_FILES)),
               "diagnostics": ("arbjax.diagnostics", dict.fromkeys(DIAGNOSTICS_FILES))}
"""What a run folder holds (`errors.unowned`): what `arbjax.train` writes, and the evaluation's
and the diagnostics' folders of the run, which `--overwrite` replaces with it. Anything else
there (a user's file, the teleop page's recordings in `RUN/teleop`) it refuses to delete."""


class RunLock:
    """An exclusive `flock` on a run folder itself (its directory, so no file of the run changes
    and the lock moves with the folder), held by the process training into it: a second
    `python -m arbjax.train` into the same folder, or an `--overwrite` of it, is refused while the
    first one trains. The lock ends with `close()` or with the process. A file system that cannot
    lock a directory gives no lock and no refusal."""

    def __init__(self, run_dir: pathlib.Path, flag: str = "--run"):
        self.fd: int | None = None
        try:
            fd = os.open(run_dir, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        except OSError:
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise UsageError(f"{flag}={run_dir}: another process is training into it; wait for it to end, "
                             "or stop it") from None
        except OSError:
            os.close(fd)
            return
        self.fd = fd

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def check_not_training(run_dir: pathlib.Path, flag: str = "--run") -> None:
    """UsageError naming the folder if a process trains into it now (`RunLock`); changes nothing."""
    RunLock(run_dir, flag).close()


def is_run_folder(path: pathlib.Path) -> bool:
    """Whether `path` holds a run of `python -m arbjax.train` (a `config.json` that reads as one)."""
    try:
        read_config(path)
    except (UsageError, TypeError):
        return False
    return True


# ------------------------------------------------------------------ checkpoints
def save_checkpoint(run_dir: pathlib.Path, state, episodes_done: int) -> pathlib.Path:
    """Writes `checkpoints/<episodes>` atomically (temp folder, then rename); impure."""
    import orbax.checkpoint as ocp

    root = pathlib.Path(run_dir) / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    final = (root / f"{episodes_done:06d}").resolve()
    tmp = final.with_name(final.name + ".partial")
    # Every process takes part in the orbax save; only the first touches the folders.
    if sharding.is_primary() and tmp.exists():
        shutil.rmtree(tmp)
    sharding.barrier("checkpoint-start")
    quiet_orbax_logs(tmp)  # a failed save is raised below, as one error
    try:
        ocp.PyTreeCheckpointer().save(tmp, sharding.unshard(state))
    except Exception as err:  # orbax raises a full disk as a ValueError ("RESOURCE_EXHAUSTED: ... No space left")
        if "No space left on device" not in str(err) and "Disk quota exceeded" not in str(err):
            raise
        quiet_failed_restore(tmp)  # its other writes, in flight, fail into a closed event loop
        if sharding.is_primary():  # the half-written checkpoint's space back
            for half in (tmp, tmp.with_name(tmp.name + ".orbax-checkpoint-tmp")):
                shutil.rmtree(half, ignore_errors=True)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(final)) from None
    _fault_point("checkpoint-written")
    if sharding.is_primary():
        write_atomic(tmp / "DONE", json.dumps({"episodes": episodes_done}))
        _fault_point("checkpoint-done")
        if final.exists():
            shutil.rmtree(final)
        tmp.rename(final)
    sharding.barrier("checkpoint-done")
    return final


def remove_partial_checkpoints(run_dir: pathlib.Path) -> None:
    """Removes the `NNNNNN.partial` folders a kill mid-save left in a run folder of arbjax's."""
    root = pathlib.Path(run_dir) / "checkpoints"
    if marker(run_dir) is None or not root.is_dir():
        return
    for p in root.iterdir():
        # orbax writes NNNNNN.partial through NNNNNN.partial.orbax-checkpoint-tmp: a failed save leaves that
        stem = p.name.removesuffix(".orbax-checkpoint-tmp")
        if stem.endswith(".partial") and stem[:-len(".partial")].isdigit() and p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)


def checkpoints(run_dir: pathlib.Path) -> list[tuple[pathlib.Path, int]]:
    """The finished checkpoints (a `DONE` marker), oldest first, with their episode counts."""
    root = pathlib.Path(run_dir) / "checkpoints"
    if not root.is_dir():
        return []
    done = sorted(p for p in root.iterdir() if p.is_dir() and p.name.isdigit() and (p / "DONE").exists())
    return [(p, int(p.name)) for p in done]


def latest_checkpoint(run_dir: pathlib.Path) -> tuple[pathlib.Path, int] | None:
    found = checkpoints(run_dir)
    return found[-1] if found else None


def load_checkpoint(path: pathlib.Path, shape_tree):
    """Restores a training state and checks it against the program's state structure."""
    import orbax.checkpoint as ocp

    target = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), shape_tree)
    quiet_failed_restore(path)  # before the read: a damaged one's warnings and threads' reports
    try:
        state = ocp.PyTreeCheckpointer().restore(pathlib.Path(path).resolve(), item=target)
    except Exception as err:  # orbax raises many types for damaged or foreign files
        quiet_failed_restore(path)
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise UsageError(f"{path}: damaged, or not a checkpoint of this run's program ({first[:200]})") from err
    leaves, want = jax.tree_util.tree_leaves_with_path(state), jax.tree_util.tree_leaves(target)
    bad = [jax.tree_util.keystr(p) for (p, a), b in zip(leaves, want) if np.shape(a) != np.shape(b)]
    if bad:
        raise UsageError(f"{path}: shapes differ from this run's program at {bad[:3]}")
    return jax.device_put(state)  # placed as they are: no XLA program per leaf, as jnp.asarray compiles


def restore_latest(run_dir: pathlib.Path, shape_tree, warn: Callable[[str], None] | None = None):
    """(state, episodes, path) of the newest checkpoint that restores, or None if there is none.

    A damaged newer checkpoint is reported through `warn` (default: stderr), naming it and the
    one used instead; UsageError if every finished checkpoint is damaged.
    """
    warn = (lambda m: print(m, file=sys.stderr)) if warn is None else warn
    found = checkpoints(run_dir)
    damaged = []
    for path, episodes in reversed(found):
        try:
            state = load_checkpoint(path, shape_tree)
        except UsageError as err:
            damaged.append((path, err))
            continue
        for _, err in damaged:
            warn(f"warning: {err}; using {path} (episode {episodes}) instead")
        return state, episodes, path
    if damaged:
        raise UsageError(f"{run_dir}: every checkpoint is damaged (the newest: {damaged[0][1]})")
    return None


# ------------------------------------------------------------------ metrics.jsonl
def append_metrics(run_dir: pathlib.Path, config: TrainConfig, metrics: dict[str, np.ndarray], start: int) -> None:
    """One JSON line per (episode, seed, variant); metrics arrays are (programs, chunk). The
    chunk's lines go out in one write, flushed and fsynced."""
    names = sorted(metrics)
    programs, chunk = np.asarray(metrics[names[0]]).shape[:2]
    variants = np.repeat(np.arange(len(config.variants)), config.seeds)
    seeds = np.tile(np.arange(config.seeds), len(config.variants))
    values = {k: np.asarray(metrics[k]) for k in names}
    lines = []
    for e in range(chunk):
        for p in range(programs):
            row = {"episode": start + e + 1, "seed": int(seeds[p]), "variant": config.variants[variants[p]]}
            row.update({k: float(values[k][p, e]) for k in names})
            lines.append(json.dumps(row) + "\n")
    path = pathlib.Path(run_dir) / "metrics.jsonl"
    with open(path, "a", encoding="utf-8") as f:
        text = "".join(lines)
        if _fault_armed("metrics-append"):  # half the chunk on disk, then the kill
            f.write(text[:len(text) // 2])
            f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


METRICS_KEYS = ("episode", "seed", "variant", "episode_return", "episode_length", "env/goal_reached")
"""The keys of a metrics row that its readers (curves, best seeds, step counts) read."""


def _row_problem(row: dict[str, Any], seeds: int) -> str | None:
    """What is wrong with a metrics row's values, or None: its episode and seed are integers in
    range, its variant a name, everything else a number."""
    for key, low, high in (("episode", 1, MAX_COUNT), ("seed", 0, seeds - 1)):
        value = row[key]
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            return f"{key}={json.dumps(value)[:40]}: must be an integer in [{low}, {high}]"
    if not isinstance(row["variant"], str):
        return f"variant={json.dumps(row['variant'])[:40]}: must be a string"
    for key, value in row.items():
        if key not in ("episode", "seed", "variant") and (isinstance(value, bool) or not isinstance(value, (int, float))):
            return f"{key}={json.dumps(value)[:40]}: must be a number"
    return None


def read_metrics(run_dir: pathlib.Path, seeds: int = MAX_COUNT) -> list[dict[str, Any]]:
    """The rows of `metrics.jsonl` ([] if there is none). A last line that a kill cut short
    (no newline at its end, or not JSON) is dropped; a damaged line before it, or a row without
    `METRICS_KEYS` or with a value of the wrong type (a seed of `seeds` or more among them), is
    a UsageError naming the file, the line and the value."""
    path = pathlib.Path(run_dir) / "metrics.jsonl"
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return []
    except OSError as err:
        raise UsageError(f"{path}: cannot be read ({err})") from None
    lines = text.split("\n")
    tail = lines.pop()  # "" after a final newline, else a line cut short
    rows = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json_loads(line)
        except json.JSONDecodeError:
            if number == len(lines) and not tail:  # the last line, cut inside a write
                break
            raise UsageError(f"{path}: line {number} is damaged (not JSON)") from None
        if not isinstance(row, dict) or not set(METRICS_KEYS) <= set(row):
            raise UsageError(f"{path}: line {number} is not a metrics row (it needs {', '.join(METRICS_KEYS)})")
        problem = _row_problem(row, seeds)
        if problem is not None:
            raise UsageError(f"{path}: line {number}: {problem}")
        rows.append(row)
    return rows


def truncate_metrics(run_dir: pathlib.Path, episodes: int) -> None:
    """Keeps only rows up to `episodes` (what the checkpoint being resumed had seen)."""
    rows = [r for r in read_metrics(run_dir) if r["episode"] <= episodes]
    write_atomic(pathlib.Path(run_dir) / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in rows))


def success_of(metrics: dict[str, np.ndarray]) -> np.ndarray:
    return np.asarray(metrics["env/goal_reached"]) > 0


def best_seeds(run_dir: pathlib.Path, variants: tuple[str, ...], seeds: int,
               upto: int | None = None) -> dict[str, int]:
    """The seed with the highest mean return over its last 10 training episodes, per variant
    (over the episodes up to `upto`, the checkpoint's, when given)."""
    rows = [r for r in read_metrics(run_dir, seeds) if upto is None or r["episode"] <= upto]
    if not rows:
        return {v: 0 for v in variants}
    last = max(r["episode"] for r in rows)
    best = {}
    for v in variants:
        means = [np.mean([r["episode_return"] for r in rows if r["variant"] == v and r["seed"] == s
                          and r["episode"] > last - 10] or [-np.inf]) for s in range(seeds)]
        best[v] = int(np.argmax(means))
    return best
