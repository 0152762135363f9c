"""The imitation dataset of Sec. IV-B: RRT -> Gauss-Newton -> env replay (`files` holds the
`Dataset` and its file format).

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
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from arbjax import compilation
from arbjax import env as env_lib
from arbjax.robot import kinematics
from arbjax.rrt_dataset import optimise, rrt
from arbjax.rrt_dataset.config import DatasetConfig
from arbjax.rrt_dataset.files import DISCARD_REASONS, STEP_FIELDS, TRAJECTORY_FIELDS, Dataset, DatasetMeta


class TooFewKept(RuntimeError):
    """`generate`'s problems yielded fewer trajectories than asked for within its attempts."""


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
    # (A traced `noise` draws the kicks whatever its value: a noise of 0 adds zeros.)
    kicks = (jnp.zeros((steps, 2), jnp.float32) if key is None or (isinstance(noise, int | float) and noise == 0)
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
    default float32 matmul may run in TF32 (10-bit mantissa), which moves the chain's forward
    kinematics by up to a millimetre, so collisions and IK convergence could be decided
    differently from the CPU; "highest" makes every device compute in float32.
    """
    config.validate().check_env(env.config)
    jitted = compilation.jit(jax.vmap(lambda key: solve_problem(env, config, key)))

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
      TooFewKept: (a RuntimeError) if `max_attempts` problems do not yield enough trajectories,
        or the kept rate so far says that they will not.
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
            raise TooFewKept(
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
        # Given up early once even a high estimate of the kept rate so far (three standard
        # errors above it, and at least 3 in `attempted` where none was kept) cannot reach the
        # trajectories asked for within the attempts left.
        likely = (num_kept + 3 + 3 * num_kept**0.5) / attempted
        if num_kept < num_trajectories and num_kept + likely * (max_attempts + batch - attempted) < num_trajectories:
            raise TooFewKept(
                f"only {num_kept} of {num_trajectories} trajectories kept after {attempted} problems, too few to "
                f"reach {num_trajectories} within {max_attempts} (discarded: "
                f"{dict(zip(DISCARD_REASONS, discarded.tolist(), strict=True))})")
        if num_kept < num_trajectories and not in_flight:
            dispatch()
    arrays = {name: np.concatenate([k[name] for k in kept]) for name in kept[0]}
    meta = DatasetMeta(env_config=env.config, config=config, seed=seed, attempted=attempted,
                       discarded=tuple(zip(DISCARD_REASONS, (int(d) for d in discarded), strict=True)))
    return Dataset(**arrays, meta=meta)
