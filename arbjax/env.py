"""BaxterReach: the planar reach-and-grasp scene of the paper's Sec. IV-A, as a Brax-style env.

The Baxter arm (MJCF in `arbjax/assets`, an `mjx.Model`) moves its gripper on a plane above a
50 cm x 50 cm table; three goal objects stand on the far edge, a vertical cylinder obstacle
near the middle, and the gripper starts behind the obstacle. The action is the gripper's planar
velocity; a damped-least-squares step turns it into joint velocities that keep the gripper's
height and its straight-down orientation, leaving its yaw free. Collisions are detected, not
simulated: every arm capsule against the obstacle, the gripper against the workspace boundary.

`R_env` (Sec. IV-A): -10 per step in collision with the obstacle, -2 per step outside the
boundary, +10 on reaching the true goal. Reaching any object ends the episode (the gripper
grasps what it reaches; `info["terminated"]`), and it is a success only if that object is the
true goal (`metrics["goal_reached"]`); the time limit truncates it (`info["truncated"]`).

Scenes (`SCENES`). The paper leaves the obstacle's height open ("one obstacle near the
middle"); it says the sub-policies must avoid it with the whole arm and that the first
decision point is "which direction to get around the obstacle" (Fig. 2e). `"paper"` (the
default) makes that true: a 12 cm obstacle, low enough that the forearm clears it, so the arm
can pass it on either side, and the left and right goals are reached around opposite sides
(`tests/test_task_structure.py`). `"tall"`, for the ablation, is a 50 cm obstacle, as tall as
the arm's reach, which the forearm hits on the +y side, so every goal is reached around the -y
side. The ending rule (`EnvConfig.end_at_any_goal`) is set apart from the scene: any object's
grasp, or (for the ablation) only the true goal's.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from arbjax.robot import command, geometry, kinematics
from arbjax.robot.workspace import (  # noqa: F401 - the env's settings and scenes are part of its API
    DEFAULT_EPISODE_END,
    DEFAULT_SCENE,
    EPISODE_ENDS,
    SCENES,
    UNTUCKED_QPOS,
    EnvConfig,
    config_from_dict,
    default_config,
    scene_config,
    workspace_geometry,
)


@functools.cache
def _initial_data() -> mjx.Data:
    """The default model's `mjx.make_data`, copied from MuJoCo's own (the same arrays), without
    the XLA programs `make_data` compiles to fill them."""
    import mujoco

    cmodel = kinematics.load_model()
    return mjx.put_data(cmodel, mujoco.MjData(cmodel))


@struct.dataclass
class Observation:
    """What later stages observe, as named fields. Positions are planar (x, y) in metres."""

    gripper_pos: jax.Array  # (2,) tool point
    gripper_vel: jax.Array  # (2,) its velocity over the last step (m/s)
    rot: jax.Array  # (2,) [cos phi, sin phi], gripper yaw
    obstacle_pos: jax.Array  # (2,)
    obstacle_radius: jax.Array  # ()
    goal_pos: jax.Array  # (G, 2)
    goal_dist: jax.Array  # (G,) gripper to each goal
    obstacle_dist: jax.Array  # () gripper to the obstacle's surface
    arm_clearance: jax.Array  # () smallest gap between any arm capsule and the obstacle

    def vector(self) -> jax.Array:
        """All fields flattened, in declaration order: (11 + 3 G,)."""
        return jnp.concatenate([jnp.ravel(x) for x in jax.tree_util.tree_leaves(self)])


@struct.dataclass
class Scene:
    """One draw of `reset`'s placements."""

    goal_pos: jax.Array  # (G, 2)
    obstacle_pos: jax.Array  # (2,)
    obstacle_radius: jax.Array  # ()
    start_pos: jax.Array  # (2,) where the gripper starts


@struct.dataclass
class State:
    """Environment state (Brax / MuJoCo Playground convention)."""

    data: mjx.Data  # qpos, qvel and the kinematic fields (xpos, xmat, site_xpos) of the arm
    obs: Observation
    reward: jax.Array  # () R_env of the last step
    done: jax.Array  # () float32, terminated or truncated
    metrics: dict[str, jax.Array]  # per-step reward terms and events
    info: dict[str, Any]  # scene, true goal, step count, terminated, truncated, home posture


class BaxterReach:
    """The planar reach environment. `reset` and `step` are pure and jit/vmap-able.

    Non-finite actions: each non-finite component is replaced by 0 (the gripper holds still
    along it) and `metrics["nonfinite_action"]` is 1 for that step; the state never holds NaN.
    """

    def __init__(self, config: EnvConfig | None = None, model: mjx.Model | None = None):
        self.config = (default_config() if config is None else config).validate()
        self.mjx_model = kinematics.load_mjx_model() if model is None else model
        self.arm = kinematics.ArmParams.from_model(self.mjx_model)
        self._data0 = _initial_data() if model is None else mjx.make_data(model)
        cmodel = kinematics.load_model()
        self._chain_body_ids = np.array(
            [cmodel.body(n).id for n in kinematics.CHAIN_BODIES])
        if not np.array_equal(self._chain_body_ids, np.arange(1, cmodel.nbody)):
            raise ValueError("the model must hold the world and the arm chain only")

    @property
    def observation_size(self) -> int:
        return 11 + 3 * self.config.num_goals

    @property
    def action_size(self) -> int:
        return 2

    # ---------------------------------------------------------------- scene and reset
    def sample_scene(self, key: jax.Array) -> Scene:
        """Draws goal, obstacle and start placements from the configured ranges."""
        c = self.config
        g = c.num_goals
        k_gx, k_gy, k_ox, k_oy, k_or, k_sx, k_sy = jax.random.split(key, 7)
        slots = jnp.linspace(c.goal_y_span[0], c.goal_y_span[1], g) if g > 1 else jnp.full(
            (1,), 0.5 * (c.goal_y_span[0] + c.goal_y_span[1]))
        jitter = jax.random.uniform(k_gy, (g,), minval=-c.goal_y_jitter, maxval=c.goal_y_jitter)
        goal_y = jnp.clip(slots + jitter, c.goal_y_span[0], c.goal_y_span[1])
        goal_x = jax.random.uniform(k_gx, (g,), minval=c.goal_x_range[0], maxval=c.goal_x_range[1])
        u = functools.partial(jax.random.uniform, shape=())
        return Scene(
            goal_pos=jnp.stack([goal_x, goal_y], -1),
            obstacle_pos=jnp.stack([u(k_ox, minval=c.obstacle_x_range[0], maxval=c.obstacle_x_range[1]),
                                    u(k_oy, minval=c.obstacle_y_range[0], maxval=c.obstacle_y_range[1])]),
            obstacle_radius=u(k_or, minval=c.obstacle_radius_range[0], maxval=c.obstacle_radius_range[1]),
            start_pos=jnp.stack([u(k_sx, minval=c.start_x_range[0], maxval=c.start_x_range[1]),
                                 u(k_sy, minval=c.start_y_range[0], maxval=c.start_y_range[1])]),
        )

    def reset(self, key: jax.Array) -> State:
        """Samples a scene and a true goal, and solves IK for the start configuration."""
        key_scene, key_goal = jax.random.split(key)
        scene = self.sample_scene(key_scene)
        true_goal = jax.random.randint(key_goal, (), 0, self.config.num_goals)
        return self.reset_to(scene, true_goal)

    def reset_to(self, scene: Scene, true_goal: jax.Array) -> State:
        """Starts an episode in a given scene with a given true goal."""
        c = self.config
        seed = jnp.asarray(UNTUCKED_QPOS, jnp.float32)
        qpos, _ = kinematics.solve_ik(
            self.arm, scene.start_pos, jnp.float32(c.plane_height), seed, c.gains(), c.ik_iterations)
        kin = kinematics.forward_kinematics(self.arm, qpos)
        zero = jnp.zeros((), jnp.float32)
        obs = self._observe(kin, jnp.zeros(2, jnp.float32), scene)
        metrics = self._events(obs, jnp.asarray(true_goal))
        metrics = {k: zero for k in metrics}
        info = {
            "scene": scene,
            "true_goal": jnp.asarray(true_goal, jnp.int32),
            "step": jnp.zeros((), jnp.int32),
            "terminated": zero,
            "truncated": zero,
            "home_qpos": qpos,
        }
        data = self._sync_data(self._data0, qpos, jnp.zeros(7, jnp.float32), kin)
        return State(data=data, obs=obs, reward=zero, done=zero, metrics=metrics, info=info)

    # ---------------------------------------------------------------- step
    def step(self, state: State, action: jax.Array) -> State:
        """Moves the gripper with planar velocity `action` (m/s) for one control period."""
        c = self.config
        action = jnp.asarray(action, jnp.float32)
        finite = jnp.isfinite(action)
        action = jnp.where(finite, action, 0.0)
        speed = jnp.sqrt(jnp.sum(action * action) + 1e-12)
        action = action * jnp.minimum(1.0, c.max_speed / speed)

        qpos = state.data.qpos
        # The chain's poses at qpos are the ones the last step (or the reset) wrote into the MJX
        # data (`_sync_data`): read back, not computed again.
        data = state.data
        kin = kinematics.from_poses(self.arm, data.xpos[1:], data.xmat[1:], data.site_xpos[0], data.site_xmat[0])
        dq = kinematics.dls_joint_velocity(
            self.arm, kin, qpos, action, jnp.float32(c.plane_height), state.info["home_qpos"], c.gains())
        qpos_next = kinematics.integrate(self.arm, qpos, dq, c.dt)
        kin_next = kinematics.forward_kinematics(self.arm, qpos_next)
        scene = state.info["scene"]
        vel = (kin_next.tool_pos[:2] - kin.tool_pos[:2]) / c.dt
        obs = self._observe(kin_next, vel, scene)
        data = self._sync_data(state.data, qpos_next, dq, kin_next)
        return self._finish(state, data, obs, finite)

    def step_unit(self, state: State, action: jax.Array) -> State:
        """`step` with velocity `max_speed * action`, `action` a normalised command: non-finite
        entries 0, its norm clipped to 1 (`ArbitrationEnv`'s a^S); the same as
        ``step(state, max_speed * command.unit_command(action))``."""
        return self.step(state, self.config.max_speed * command.unit_command(jnp.asarray(action, jnp.float32)))

    def _finish(self, state: State, data: mjx.Data, obs: Observation, finite: jax.Array) -> State:
        """The step's events, reward and episode end from its observation."""
        c = self.config
        metrics = self._events(obs, state.info["true_goal"])
        metrics["nonfinite_action"] = 1.0 - jnp.all(finite, axis=-1).astype(jnp.float32)
        reward = metrics["reward_collision"] + metrics["reward_boundary"] + metrics["reward_goal"]
        if "reward_wrong_goal" in metrics:
            reward = reward + metrics["reward_wrong_goal"]
        step = state.info["step"] + 1
        # Reaching an object grasps it (a failure if it is not the true goal); the "tall" scene's
        # rule: only the true goal ends the episode.
        terminated = metrics["any_goal_reached"] if c.end_at_any_goal else metrics["goal_reached"]
        truncated = (1.0 - terminated) * (step >= c.episode_length).astype(jnp.float32)
        info = {**state.info, "step": step, "terminated": terminated, "truncated": truncated}
        return state.replace(
            data=data, obs=obs, reward=reward, done=jnp.maximum(terminated, truncated), metrics=metrics, info=info)

    # ---------------------------------------------------------------- pieces
    def _observe(self, kin: kinematics.Kinematics, vel: jax.Array, scene: Scene) -> Observation:
        pos = kin.tool_pos[:2]
        yaw = kin.tool_rot[:2, 0]
        rot = yaw / jnp.sqrt(jnp.sum(yaw * yaw) + 1e-12)
        goal_dist = jnp.sqrt(jnp.sum((scene.goal_pos - pos) ** 2, -1) + 1e-12)
        centre = jnp.sqrt(jnp.sum((scene.obstacle_pos - pos) ** 2) + 1e-12)
        return Observation(
            gripper_pos=pos, gripper_vel=vel, rot=rot, obstacle_pos=scene.obstacle_pos,
            obstacle_radius=scene.obstacle_radius, goal_pos=scene.goal_pos, goal_dist=goal_dist,
            obstacle_dist=centre - scene.obstacle_radius,
            arm_clearance=jnp.min(self.capsule_clearance(kin, scene)))

    def capsule_clearance(self, kin: kinematics.Kinematics, scene: Scene) -> jax.Array:
        """(C,) gap between each arm capsule and the obstacle; < 0 is a collision.

        The obstacle is the vertical segment from the table to `obstacle_height` above it,
        swept by its radius (a capsule, so its top edge is rounded; the arm works well below
        the top).
        """
        c = self.config
        base = jnp.concatenate([scene.obstacle_pos, jnp.array([c.table_height], jnp.float32)])
        top = base + jnp.array([0.0, 0.0, c.obstacle_height], jnp.float32)
        dist = geometry.segment_segment_distance(kin.capsule_a, kin.capsule_b, base, top)
        return dist - self.arm.capsule_radius - scene.obstacle_radius

    def _events(self, obs: Observation, true_goal: jax.Array) -> dict[str, jax.Array]:
        c = self.config
        (x0, y0), (x1, y1) = c.workspace_bounds()
        p = obs.gripper_pos
        collision = (obs.arm_clearance < 0).astype(jnp.float32)
        outside = ((p[0] < x0) | (p[0] > x1) | (p[1] < y0) | (p[1] > y1)).astype(jnp.float32)
        reached = (obs.goal_dist < c.goal_tolerance).astype(jnp.float32)
        goal_reached = reached[true_goal]
        wrong = {}
        if c.end_at_any_goal and c.reward_wrong_goal:  # (static: no op where it is 0)
            wrong = {"reward_wrong_goal": c.reward_wrong_goal * (jnp.max(reached, axis=-1) - goal_reached)}
        return {
            "collision": collision,
            "boundary": outside,
            "goal_reached": goal_reached,
            "any_goal_reached": jnp.max(reached, axis=-1),
            "reward_collision": c.reward_collision * collision,
            "reward_boundary": c.reward_boundary * outside,
            "reward_goal": c.reward_goal * goal_reached,
            "nonfinite_action": jnp.zeros((), jnp.float32),
            **wrong,
        }

    def _sync_data(self, data: mjx.Data, qpos, qvel, kin: kinematics.Kinematics) -> mjx.Data:
        """Writes the chain's kinematics into the MJX data (world body first, then the chain)."""
        xpos = jnp.concatenate([jnp.zeros((1, 3), jnp.float32), kin.body_pos])
        xmat = jnp.concatenate([jnp.eye(3, dtype=jnp.float32)[None], kin.body_rot])
        return data.replace(
            qpos=qpos, qvel=qvel, xpos=xpos, xmat=xmat,
            site_xpos=kin.tool_pos[None], site_xmat=kin.tool_rot[None])


def hold_when_done(state: Any, next_state: Any) -> Any:
    """`next_state` while the episode runs, `state` once it is over (for fixed-length scans).

    Works on any state pytree with a `done` field (BaxterReach's and the arbitration task's).
    """
    return jax.tree_util.tree_map(lambda old, new: jnp.where(state.done > 0, old, new), state, next_state)


def make(config: EnvConfig | None = None) -> BaxterReach:
    """Builds the environment (validating its config)."""
    return BaxterReach(config)
