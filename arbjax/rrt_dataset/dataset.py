"""The imitation dataset of Sec. IV-B: RRT -> Gauss-Newton -> env replay, and its file format.

One planning problem is a scene drawn by `env.sample_scene` and a goal drawn uniformly among
its goals. `make_generate_batch` solves a batch of them in one compiled call:

1. `rrt.plan` finds a collision-free planar path for the whole arm;
2. it is resampled to T waypoints, lifted to joint space by warm-started IK, and optimised by
   `optimise.gauss_newton`;
3. the optimised tool path is cut into points `speed * dt` apart (one env step each), and the
   env replays it from `env.reset_to(scene, goal)`: at step t the action is the planar
   velocity from the gripper's actual position to the next point, clipped to the env's
   max_speed. The samples are the env's own observations and the actions it was given.

A trajectory is kept only if its replay never collides (`metrics["collision"]`, the env's
whole-arm check), never leaves the workspace, and ends by reaching its own goal (the env's
termination, within `goal_tolerance`) inside the episode length; the others are counted by
reason and discarded.

File format (`save` / `load`): one `.npz` (a zip of `.npy` members, readable by `np.load`)
holding the arrays and a member `header.json` with the format version, env and dataset
configs, seed, discard counts, array shapes and a sha256 of the array bytes; the zip's
archive comment (the file's last 64 bytes) is the sha256 of all the bytes before it.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import hashlib
import io
import json
import os
import pathlib
import tempfile
import zipfile
import zlib
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from arbjax import env as env_lib
from arbjax import kinematics
from arbjax.rrt_dataset import optimise, rrt
from arbjax.rrt_dataset.config import DatasetConfig

FORMAT_VERSION = 1
HEADER_NAME = "header.json"
# Why a problem was discarded, in the order the checks are applied (the first failing wins).
DISCARD_REASONS = ("no_rrt_path", "collision", "left_workspace", "wrong_goal", "goal_not_reached")
# Per-step arrays, (M, L, ...) with L = episode_length; steps past `length` are zero.
STEP_FIELDS = ("qpos", "gripper_pos", "gripper_vel", "rot", "arm_clearance", "action")
TRAJECTORY_FIELDS = ("length", "goal_index", "goal_pos", "obstacle_pos", "obstacle_radius",
                     "start_pos", "final_gripper_pos", "problem_index")


@struct.dataclass
class Batch:
    """Everything `make_generate_batch` returns for B problems (kept or not)."""

    qpos: jax.Array  # (B, L, 7) float32 arm configuration at each step (before the action)
    gripper_pos: jax.Array  # (B, L, 2) float32 observation: gripper position
    gripper_vel: jax.Array  # (B, L, 2) float32 observation: its velocity over the last step
    rot: jax.Array  # (B, L, 2) float32 observation: [cos phi, sin phi]
    arm_clearance: jax.Array  # (B, L) float32 observation: smallest arm-obstacle gap
    action: jax.Array  # (B, L, 2) float32 planar velocity given to env.step
    length: jax.Array  # (B,) int32 steps until the episode ended
    goal_index: jax.Array  # (B,) int32 the goal of the trajectory
    goal_pos: jax.Array  # (B, G, 2) float32 all goals of the scene
    obstacle_pos: jax.Array  # (B, 2) float32
    obstacle_radius: jax.Array  # (B,) float32
    start_pos: jax.Array  # (B, 2) float32 the scene's start
    final_gripper_pos: jax.Array  # (B, 2) float32 gripper position after the last action
    reason: jax.Array  # (B,) int32 index into DISCARD_REASONS, -1 when kept
    rrt_found: jax.Array  # (B,) bool
    gn_cost: jax.Array  # (B, I + 1) float32 optimiser cost per iteration
    min_clearance: jax.Array  # (B,) float32 smallest arm clearance of the replay's states


@dataclasses.dataclass(frozen=True)
class DatasetMeta:
    """Provenance of a dataset (static; the header of its file)."""

    env_config: env_lib.EnvConfig
    config: DatasetConfig
    seed: int | None
    attempted: int  # problems solved to obtain the kept trajectories
    discarded: tuple[tuple[str, int], ...]  # (reason, count) for each of DISCARD_REASONS
    format_version: int = FORMAT_VERSION


@struct.dataclass
class Dataset:
    """M kept trajectories, padded to the episode length L; a pytree of numpy arrays.

    Sample t of trajectory i (t < length[i]) is the env's observation before step t and the
    action taken there; `final_gripper_pos` is where the last action led (at the goal).
    `problem_index` is each trajectory's index in the stream of problems drawn from the seed.
    """

    qpos: np.ndarray  # (M, L, 7) float32
    gripper_pos: np.ndarray  # (M, L, 2) float32
    gripper_vel: np.ndarray  # (M, L, 2) float32
    rot: np.ndarray  # (M, L, 2) float32 [cos phi, sin phi]
    arm_clearance: np.ndarray  # (M, L) float32
    action: np.ndarray  # (M, L, 2) float32
    length: np.ndarray  # (M,) int32
    goal_index: np.ndarray  # (M,) int32
    goal_pos: np.ndarray  # (M, G, 2) float32
    obstacle_pos: np.ndarray  # (M, 2) float32
    obstacle_radius: np.ndarray  # (M,) float32
    start_pos: np.ndarray  # (M, 2) float32
    final_gripper_pos: np.ndarray  # (M, 2) float32
    problem_index: np.ndarray  # (M,) int64
    meta: DatasetMeta = struct.field(pytree_node=False)

    @property
    def num_trajectories(self) -> int:
        return int(self.length.shape[0])

    @property
    def mask(self) -> np.ndarray:
        """(M, L) bool, true on the valid steps t < length."""
        return np.arange(self.gripper_pos.shape[1])[None, :] < self.length[:, None]

    def arrays(self) -> dict[str, np.ndarray]:
        """The data arrays by name (no metadata)."""
        return {name: getattr(self, name) for name in STEP_FIELDS + TRAJECTORY_FIELDS}

    def samples(self) -> dict[str, np.ndarray]:
        """The valid steps flattened to (S, ...) arrays for imitation (host-side, not jittable).

        Keys: the per-step fields, plus per step the trajectory's `goal` (its goal's position),
        `obstacle_pos`, `obstacle_radius`, `goal_index` and `trajectory` (row index).
        """
        mask = self.mask
        rows = np.nonzero(mask)[0]
        out = {name: getattr(self, name)[mask] for name in STEP_FIELDS}
        out["goal"] = self.goal_pos[rows, self.goal_index[rows]]
        out["obstacle_pos"] = self.obstacle_pos[rows]
        out["obstacle_radius"] = self.obstacle_radius[rows]
        out["goal_index"] = self.goal_index[rows]
        out["trajectory"] = rows
        return out


@struct.dataclass
class Replay:
    """What `replay` records at each of its L steps."""

    obs: env_lib.Observation  # observation before the step, fields (L, ...)
    qpos: jax.Array  # (L, 7) float32 arm configuration before the step
    action: jax.Array  # (L, 2) float32 the action given to env.step
    metrics: dict[str, jax.Array]  # the step's metrics, (L,) each
    next_gripper_pos: jax.Array  # (L, 2) float32 gripper position after the step
    next_clearance: jax.Array  # (L,) float32 arm clearance after the step
    done: jax.Array  # (L,) float32 episode over after the step


def replay(env: env_lib.BaxterReach, state: env_lib.State, reference: jax.Array,
           key: jax.Array | None = None, noise: float = 0.0) -> Replay:
    """Drives the env along `reference` points, one step per point, recording what it saw.

    Action at step t: a_t = clip((p*_{t+1} - p_t) / dt) with p_t the gripper's position and
    the clip to `max_speed` in norm. The feedback on p_t keeps the gripper on the path despite
    the controller's small tracking error. Without `noise` the env applies exactly a_t, so
    each recorded (observation, action) pair is one the env really produced; with it (DART)
    the env applies clip(a_t + noise * max_speed * N(0, I)) and a_t, the correction back to
    the path from where the noise led, is recorded.

    Args:
      env: the environment.
      state: the state after `env.reset_to`.
      reference: (L + 1, 2) points, the first at the start.
      key: PRNG key of the injected noise (needed when `noise` > 0).
      noise: per-axis std of the injected noise, a multiple of max_speed.

    Returns:
      The L steps. The env keeps stepping after the episode ends; `done` says where it did.
    """
    c = env.config
    steps = reference.shape[0] - 1
    kicks = (jnp.zeros((steps, 2), jnp.float32) if key is None or noise == 0
             else noise * c.max_speed * jax.random.normal(key, (steps, 2), jnp.float32))

    def clip(a):
        speed = jnp.sqrt(jnp.sum(a * a) + 1e-12)
        return a * jnp.minimum(1.0, c.max_speed / speed)

    def act(state, step):
        target, kick = step
        action = clip((target - state.obs.gripper_pos) / c.dt)
        nxt = env.step(state, clip(action + kick))
        return nxt, Replay(obs=state.obs, qpos=state.data.qpos, action=action, metrics=nxt.metrics,
                           next_gripper_pos=nxt.obs.gripper_pos,
                           next_clearance=nxt.obs.arm_clearance, done=nxt.done)

    return jax.lax.scan(act, state, (reference[1:], kicks))[1]


def solve_problem(env: env_lib.BaxterReach, config: DatasetConfig, key: jax.Array) -> Batch:
    """Draws one problem from `key` and runs plan, optimise and replay (unbatched `Batch`)."""
    c = env.config
    cfg = config
    key_scene, key_goal, key_plan, key_start, key_noise = jax.random.split(key, 5)
    scene = env.sample_scene(key_scene)
    if cfg.start_x_range is not None or cfg.start_y_range is not None:
        box = jnp.asarray([cfg.start_x_range or c.start_x_range, cfg.start_y_range or c.start_y_range])  # (xy, lo/hi)
        scene = scene.replace(start_pos=jax.random.uniform(key_start, (2,), minval=box[:, 0], maxval=box[:, 1]))
    goal_index = jax.random.randint(key_goal, (), 0, c.num_goals)
    goal_xy = scene.goal_pos[goal_index]
    state = env.reset_to(scene, goal_index)
    start_qpos, start_xy = state.data.qpos, state.obs.gripper_pos

    plan = rrt.plan(env, scene, start_qpos, start_xy, goal_index, key_plan, cfg)
    waypoints = rrt.resample(plan.path_xy, cfg.waypoints)
    qpos_init = optimise.initial_trajectory(env, cfg, start_qpos, waypoints)
    problem = optimise.Problem(scene=scene, goal_index=goal_index, start_xy=start_xy,
                               goal_xy=goal_xy, home_qpos=start_qpos)
    result = optimise.gauss_newton(env, cfg, problem, qpos_init)

    tool_xy = jax.vmap(lambda q: kinematics.forward_kinematics(env.arm, q).tool_pos[:2])(result.qpos)
    path = jnp.concatenate([start_xy[None], tool_xy[1:-1], goal_xy[None]], axis=0)
    steps = c.episode_length
    reference = rrt.points_at_arclength(path, jnp.arange(steps + 1) * (cfg.speed * c.dt))
    run = replay(env, state, reference, key_noise, cfg.replay_noise)
    obs, metrics = run.obs, run.metrics

    # Step t is a sample iff the episode had not ended before it.
    ended_before = jnp.concatenate([jnp.zeros(1, bool), jnp.cumsum(run.done) > 0])[:-1]
    valid = ~ended_before
    length = jnp.sum(valid).astype(jnp.int32)
    last = jnp.maximum(length - 1, 0)
    any_event = lambda name: jnp.any(valid & (metrics[name] > 0))  # noqa: E731
    collided = any_event("collision") | (state.obs.arm_clearance < 0)
    checks = jnp.stack([
        ~plan.found,
        collided,
        any_event("boundary"),
        any_event("any_goal_reached") & ~any_event("goal_reached"),
        metrics["goal_reached"][last] <= 0,
    ])
    reason = jnp.where(jnp.any(checks), jnp.argmax(checks), -1).astype(jnp.int32)
    mask = lambda x: jnp.where(valid.reshape((-1,) + (1,) * (x.ndim - 1)), x, 0)  # noqa: E731
    return Batch(
        qpos=mask(run.qpos),
        gripper_pos=mask(obs.gripper_pos),
        gripper_vel=mask(obs.gripper_vel),
        rot=mask(obs.rot),
        arm_clearance=mask(obs.arm_clearance),
        action=mask(run.action),
        length=length,
        goal_index=goal_index.astype(jnp.int32),
        goal_pos=scene.goal_pos,
        obstacle_pos=scene.obstacle_pos,
        obstacle_radius=scene.obstacle_radius,
        start_pos=scene.start_pos,
        final_gripper_pos=run.next_gripper_pos[last],
        reason=reason,
        rrt_found=plan.found,
        gn_cost=result.cost,
        min_clearance=jnp.minimum(state.obs.arm_clearance,
                                  jnp.min(jnp.where(valid, run.next_clearance, jnp.inf))),
    )


def problem_keys(key: jax.Array, start: int, num: int) -> jax.Array:
    """Keys of problems start..start+num-1: key_i = fold_in(key, i).

    Indexing problems this way makes the dataset independent of the batch size.
    """
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(start, start + num))


@functools.lru_cache(maxsize=8)
def make_generate_batch(env: env_lib.BaxterReach, config: DatasetConfig
                        ) -> Callable[[jax.Array], Batch]:
    """Returns the jitted, vmapped core `generate_batch(keys (B,)) -> Batch`.

    Pure: one problem per key (`solve_problem`), no host interaction. B is the leading size
    of `keys`; each distinct B compiles once (the jitted function is the result's `jitted`
    attribute). Cached per (env, config), so repeated `generate` calls reuse the program.

    The program is traced with `jax.default_matmul_precision("highest")`: on GPUs JAX's
    default float32 matmul may run in TF32 (10-bit mantissa), which put the chain's forward
    kinematics up to 0.7 mm off on an H100, so collisions and IK convergence could be decided
    differently from the CPU; "highest" makes every device compute in float32, at no
    measurable cost (1.14 s against 1.20 s for a batch of 25,600 on the H100).
    """
    config.validate().check_env(env.config)
    jitted = jax.jit(jax.vmap(lambda key: solve_problem(env, config, key)))

    @functools.wraps(jitted)
    def generate_batch(keys: jax.Array) -> Batch:
        with jax.default_matmul_precision("highest"):
            return jitted(keys)

    generate_batch.jitted = jitted
    return generate_batch


def generate(
    env: env_lib.BaxterReach,
    key: jax.Array,
    num_trajectories: int,
    config: DatasetConfig | None = None,
    *,
    seed: int | None = None,
    max_attempts: int | None = None,
    progress: Any = None,
) -> Dataset:
    """Generates `num_trajectories` kept trajectories (impure shell around the jitted core).

    Problems are solved `config.batch_size` at a time, in problem-index order, until enough
    are kept; the first `num_trajectories` kept ones (by problem index) form the dataset, so
    the result does not depend on the batch size. A batch that may be needed is dispatched
    before the previous one is filtered, to keep the device busy; one that turns out not to
    be needed is dropped.

    Args:
      env: the environment whose reset distribution and collision check are used.
      key: PRNG key of the problem stream.
      num_trajectories: trajectories to keep (>= 1).
      config: pipeline settings (default `DatasetConfig()`).
      seed: recorded in the metadata (the integer `key` was made from), if any.
      max_attempts: dispatch no batch past this many problems (default 4 x num_trajectories
        + one batch).
      progress: optional callable `progress(kept, attempted, discarded_total)` called after
        every batch (the CLI passes a tqdm update).

    Returns:
      The dataset; its `meta` counts the attempted and discarded problems.

    Raises:
      ValueError: for a bad `num_trajectories` or config.
      RuntimeError: if `max_attempts` problems do not yield enough trajectories.
    """
    config = DatasetConfig() if config is None else config
    if not isinstance(num_trajectories, int) or num_trajectories < 1:
        raise ValueError(f"num_trajectories={num_trajectories!r} must be an integer >= 1")
    batch = config.batch_size
    max_attempts = 4 * num_trajectories + batch if max_attempts is None else max_attempts
    core = make_generate_batch(env, config)
    kept: list[dict[str, np.ndarray]] = []
    num_kept, attempted, dispatched = 0, 0, 0
    discarded = np.zeros(len(DISCARD_REASONS), np.int64)
    in_flight: list[tuple[int, Batch]] = []

    def dispatch() -> None:
        nonlocal dispatched
        if dispatched >= max_attempts:
            raise RuntimeError(
                f"only {num_kept} of {num_trajectories} trajectories kept after {attempted} "
                f"problems (discarded: {dict(zip(DISCARD_REASONS, discarded.tolist(), strict=True))})")
        in_flight.append((dispatched, core(problem_keys(key, dispatched, batch))))
        dispatched += batch

    dispatch()
    while num_kept < num_trajectories:
        start, result = in_flight.pop(0)
        # Dispatch the next batch before waiting for this one (JAX runs it asynchronously), so
        # the device works while the host filters, unless the kept rate so far says that the
        # batches in flight will do.
        rate = num_kept / attempted if attempted else 1.0
        if num_kept + rate * (dispatched - start) < num_trajectories:
            dispatch()
        out = jax.device_get(result)
        ok = out.reason < 0
        # Count only problems up to the last one needed, so counts match the kept prefix.
        need = num_trajectories - num_kept
        cut = int(np.nonzero(np.cumsum(ok) == need)[0][0]) + 1 if ok.sum() >= need else batch
        ok, reason = ok[:cut], out.reason[:cut]
        discarded += np.bincount(reason[reason >= 0], minlength=len(DISCARD_REASONS))
        arrays = {name: np.asarray(getattr(out, name))[:cut][ok]
                  for name in STEP_FIELDS + TRAJECTORY_FIELDS if name != "problem_index"}
        arrays["problem_index"] = start + np.nonzero(ok)[0].astype(np.int64)
        kept.append(arrays)
        num_kept += int(ok.sum())
        attempted = start + cut
        if progress is not None:
            progress(num_kept, attempted, int(discarded.sum()))
        if num_kept < num_trajectories and not in_flight:
            dispatch()
    arrays = {name: np.concatenate([k[name] for k in kept]) for name in kept[0]}
    meta = DatasetMeta(env_config=env.config, config=config, seed=seed, attempted=attempted,
                       discarded=tuple(zip(DISCARD_REASONS, (int(d) for d in discarded), strict=True)))
    return Dataset(**arrays, meta=meta)


# ---------------------------------------------------------------------------- file format
def checksum(arrays: dict[str, np.ndarray]) -> str:
    """sha256 over the arrays in name order: name, dtype, shape, then the C-order bytes."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _config_dict(config: Any) -> dict[str, Any]:
    """A dataclass config as JSON would store it (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def header(dataset: Dataset) -> dict[str, Any]:
    """The JSON header `save` writes for `dataset`."""
    arrays = dataset.arrays()
    m = dataset.meta
    return {
        "format": "arbjax.rrt_dataset",
        "format_version": m.format_version,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "seed": m.seed,
        "num_trajectories": dataset.num_trajectories,
        "num_samples": int(dataset.length.sum()),
        "attempted": m.attempted,
        "discarded": dict(m.discarded),
        "env_config": _config_dict(m.env_config),
        "dataset_config": _config_dict(m.config),
        "arrays": {k: {"dtype": v.dtype.str, "shape": list(v.shape)} for k, v in arrays.items()},
        "sha256": checksum(arrays),
        "sha256_of": "the arrays in name order, each as 'name|dtype|shape|' then its C-order bytes",
    }


# The zip's archive comment, its last bytes, holds the hex sha256 of every byte before it, so
# that any flipped byte of the file (zip metadata included, which neither the members' CRC-32
# nor the arrays' sha256 cover) is detected.
_TRAILER = 64


def _file_digest(f: Any, size: int) -> str:
    h = hashlib.sha256()
    f.seek(0)
    left = size
    while left > 0:
        chunk = f.read(min(left, 1 << 22))
        if not chunk:
            break
        h.update(chunk)
        left -= len(chunk)
    return h.hexdigest()


def _seal(f: Any) -> None:
    """Overwrites the trailing `_TRAILER` bytes of the open file `f` with the digest."""
    size = f.seek(0, os.SEEK_END)
    digest = _file_digest(f, size - _TRAILER)
    f.seek(size - _TRAILER)
    f.write(digest.encode())


def seal_file(path: str | os.PathLike) -> None:
    """Rewrites the whole-file checksum of a dataset file in place (for tools that edit one).

    The file must end with a `_TRAILER`-byte zip archive comment, as `save` writes it.
    """
    with open(path, "r+b") as f:
        _seal(f)


def save(dataset: Dataset, path: str | os.PathLike, *, overwrite: bool = False) -> pathlib.Path:
    """Writes `dataset` to `path` (an `.npz`) atomically. Impure: writes the file system.

    The file is written to a temporary file in the same directory, flushed to disk, and then
    moved onto `path` in one rename, so a crash never leaves a partial file at `path` and
    never destroys a dataset already there unless `overwrite` is set (and then only once the
    new one is complete).

    Raises:
      FileExistsError: if `path` exists and `overwrite` is false.
    """
    path = pathlib.Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True (--overwrite) to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    head = json.dumps(header(dataset), indent=2, sort_keys=True).encode()
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o644)  # mkstemp makes it private (0600); a dataset is for sharing
        with os.fdopen(fd, "w+b") as f:
            with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as z:
                z.comment = b"0" * _TRAILER
                z.writestr(HEADER_NAME, head)
                for name, a in dataset.arrays().items():
                    buf = io.BytesIO()
                    np.lib.format.write_array(buf, np.ascontiguousarray(a), allow_pickle=False)
                    z.writestr(f"{name}.npy", buf.getvalue())
            _seal(f)
            f.flush()
            os.fsync(f.fileno())
        if overwrite:
            os.replace(tmp, path)
        else:
            # link() fails if `path` appeared meanwhile: no race can clobber another dataset.
            os.link(tmp, path)
            os.unlink(tmp)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def read_header(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON header of a dataset file, unverified.

    Raises:
      ValueError: naming the file, if it is not a readable dataset.
    """
    path = pathlib.Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            return json.loads(z.read(HEADER_NAME))
    except (zipfile.BadZipFile, zlib.error, KeyError, json.JSONDecodeError, UnicodeDecodeError,
            OSError, EOFError) as e:
        raise ValueError(f"{path}: not a readable arbjax.rrt_dataset file "
                         f"({type(e).__name__}: {e})") from e


def load(path: str | os.PathLike,
         expected_env_config: env_lib.EnvConfig | None = None) -> Dataset:
    """Reads and verifies a dataset written by `save`.

    Checks, in order: the file is a dataset zip with a header; its format version is
    `FORMAT_VERSION`; the sha256 of the whole file matches its trailer; every array listed in the header is present with its dtype and shape;
    the sha256 of the arrays matches the header; and, if given, `expected_env_config` equals
    the env config the dataset was generated with.

    Raises:
      ValueError: naming the file and what is wrong, for any failed check.
    """
    path = pathlib.Path(path)
    head = read_header(path)
    version = head.get("format_version")
    if head.get("format") != "arbjax.rrt_dataset" or version != FORMAT_VERSION:
        raise ValueError(
            f"{path}: format {head.get('format')!r} version {version!r}, but this arbjax reads "
            f"arbjax.rrt_dataset version {FORMAT_VERSION}")
    with open(path, "rb") as f:
        size = f.seek(0, os.SEEK_END)
        digest = _file_digest(f, size - _TRAILER)
        f.seek(max(size - _TRAILER, 0))
        trailer = f.read()
    if trailer != digest.encode():
        raise ValueError(f"{path}: file checksum mismatch (sha256 of its bytes is {digest[:16]}..., "
                         f"its trailer says {trailer[:16]!r}...): the file is corrupt")
    arrays: dict[str, np.ndarray] = {}
    expected = set(STEP_FIELDS + TRAJECTORY_FIELDS)
    if set(head.get("arrays", {})) != expected:
        raise ValueError(f"{path}: header lists arrays {sorted(head.get('arrays', {}))}, "
                         f"expected {sorted(expected)}")
    try:
        with zipfile.ZipFile(path) as z:
            for name, spec in head["arrays"].items():
                a = np.lib.format.read_array(io.BytesIO(z.read(f"{name}.npy")), allow_pickle=False)
                if a.dtype.str != spec["dtype"] or list(a.shape) != spec["shape"]:
                    raise ValueError(f"{path}: array {name} is {a.dtype.str}{list(a.shape)}, header "
                                     f"says {spec['dtype']}{spec['shape']}")
                arrays[name] = a
    except (zipfile.BadZipFile, zlib.error, KeyError, OSError, EOFError) as e:
        raise ValueError(f"{path}: corrupt dataset file ({type(e).__name__}: {e})") from e
    except ValueError as e:
        if str(e).startswith(str(path)):
            raise
        raise ValueError(f"{path}: corrupt dataset file ({e})") from e
    digest = checksum(arrays)
    if digest != head.get("sha256"):
        raise ValueError(f"{path}: checksum mismatch (arrays hash to {digest}, header says "
                         f"{head.get('sha256')}): the file is corrupt")
    # (`fused_step`, which files of earlier versions hold, never changed the task or its data.)
    task = lambda d: {k: v for k, v in d.items() if k != "fused_step"}  # noqa: E731
    if expected_env_config is not None and task(_config_dict(expected_env_config)) != task(head["env_config"]):
        want, got = task(_config_dict(expected_env_config)), task(head["env_config"])
        diff = {k: (got.get(k), want.get(k)) for k in sorted(set(want) | set(got))
                if got.get(k) != want.get(k)}
        raise ValueError(f"{path}: generated with another env config; (file, expected) differ "
                         f"at {diff}")
    try:
        env_config = env_lib.config_from_dict(head["env_config"])
        config = DatasetConfig(**{k: tuple(v) if isinstance(v, list) else v
                                  for k, v in head["dataset_config"].items()})
    except TypeError as e:
        raise ValueError(f"{path}: its configs do not match this arbjax's fields ({e})") from e
    meta = DatasetMeta(env_config=env_config, config=config, seed=head.get("seed"),
                       attempted=int(head["attempted"]),
                       discarded=tuple((k, int(head["discarded"].get(k, 0))) for k in DISCARD_REASONS),
                       format_version=version)
    return Dataset(**arrays, meta=meta)
