"""The env's settings (`EnvConfig`): the table, the objects, the obstacle, the arm's start, the
controller and the reward; the named scenes (`SCENES`) and ending rules (`EPISODE_ENDS`).
`arbjax.env` re-exports them; its docstring describes the scenes."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from arbjax._validate import Fields
from arbjax.robot import kinematics

# Baxter's "untucked" right-arm posture (s0, s1, e0, e1, w0, w1, w2), which holds the gripper
# pointing down over the table; the IK of `reset` starts here and the controller's
# null-space term pulls back toward the configuration `reset` found.
UNTUCKED_QPOS = (0.08, -1.0, 1.19, 1.94, -0.67, 1.03, 0.5)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Scene, control and reward settings. Lengths in metres, times in seconds.

    All fields are static (they shape the compiled program); `validate` checks them.
    """

    num_goals: int = 3
    episode_length: int = 80  # control steps before truncation
    dt: float = 0.1  # control period
    max_speed: float = 0.15  # top planar speed of the gripper (m/s); actions are clipped to it
    plane_height: float = -0.30  # height of the tool point in the base frame
    table_height: float = -0.40  # table top
    workspace_center: tuple[float, float] = (0.45, -0.35)
    workspace_size: float = 0.50  # side of the square workspace
    # Goals: x drawn in goal_x_range, y at equally spaced slots over goal_y_span, jittered.
    goal_x_range: tuple[float, float] = (0.63, 0.67)
    goal_y_span: tuple[float, float] = (-0.53, -0.17)
    goal_y_jitter: float = 0.02
    goal_radius: float = 0.025
    goal_tolerance: float = 0.03  # the gripper reaches a goal within this planar distance
    obstacle_x_range: tuple[float, float] = (0.43, 0.48)
    obstacle_y_range: tuple[float, float] = (-0.39, -0.31)
    obstacle_radius_range: tuple[float, float] = (0.035, 0.045)
    obstacle_height: float = 0.12  # the cylinder stands on the table up to this height
    start_x_range: tuple[float, float] = (0.22, 0.27)
    start_y_range: tuple[float, float] = (-0.40, -0.30)
    # Reaching any object ends the episode (a failure unless it is the true goal); False: the
    # episode ends only at the true goal (the "tall" scene's rule), passing by the others.
    end_at_any_goal: bool = True
    reward_collision: float = -10.0
    reward_boundary: float = -2.0
    reward_goal: float = 10.0
    # R_env of grasping another object than the true goal (`end_at_any_goal` only): the paper's
    # episodes end at the true goal, so it names no reward for this ending.
    reward_wrong_goal: float = 0.0
    ik_iterations: int = 40
    dls_damping: float = 0.05
    height_gain: float = 5.0
    orientation_gain: float = 5.0
    posture_gain: float = 0.5
    max_joint_speed: float = 2.0

    def replace(self, **kwargs: Any) -> EnvConfig:
        return dataclasses.replace(self, **kwargs)

    def validate(self) -> EnvConfig:
        """Raises ValueError naming the first bad value; returns self."""
        check = Fields(self)
        check.integer("num_goals", "episode_length", "ik_iterations", low=1)
        check.number("dt", "max_speed", "workspace_size", "goal_radius", "goal_tolerance",
                     "obstacle_height", "dls_damping", "max_joint_speed", low=0, open_low=True)
        check.number("height_gain", "orientation_gain", "posture_gain", "goal_y_jitter", low=0)
        check.pair("goal_x_range", "goal_y_span", "obstacle_x_range", "obstacle_y_range",
                   "obstacle_radius_range", "start_x_range", "start_y_range")
        check.number("reward_collision", "reward_boundary", "reward_goal", "reward_wrong_goal")
        check.number("plane_height", "table_height", "workspace_center")
        if self.obstacle_radius_range[0] <= 0:
            check.fail("obstacle_radius_range", "must be > 0")
        if self.dt * self.max_speed > 2 * self.goal_tolerance:
            check.fail("max_speed", f"moves {self.dt * self.max_speed:.3f} m a step, more than twice "
                                    f"goal_tolerance={self.goal_tolerance!r}: goals could be skipped")
        if self.plane_height <= self.table_height:
            check.fail("plane_height", f"must be above table_height={self.table_height!r}")
        lo, hi = self.workspace_bounds()
        for name in ("goal_x_range", "obstacle_x_range", "start_x_range"):
            r = getattr(self, name)
            if r[0] < lo[0] or r[1] > hi[0]:
                check.fail(name, f"leaves the workspace x range {(lo[0], hi[0])}")
        for name in ("goal_y_span", "obstacle_y_range", "start_y_range"):
            r = getattr(self, name)
            if r[0] < lo[1] or r[1] > hi[1]:
                check.fail(name, f"leaves the workspace y range {(lo[1], hi[1])}")
        _check_reachable(self)
        return self

    def workspace_bounds(self) -> tuple[tuple[float, float], tuple[float, float]]:
        h = self.workspace_size / 2
        cx, cy = self.workspace_center
        return (cx - h, cy - h), (cx + h, cy + h)

    def gains(self) -> kinematics.DLSGains:
        return kinematics.DLSGains(
            damping=self.dls_damping,
            height_gain=self.height_gain,
            orientation_gain=self.orientation_gain,
            posture_gain=self.posture_gain,
            max_joint_speed=self.max_joint_speed,
        )


def default_config() -> EnvConfig:
    """The scene of the paper: three goals, one obstacle, 50 cm x 50 cm workspace."""
    return EnvConfig()


def config_from_dict(data: dict[str, Any]) -> EnvConfig:
    """An `EnvConfig` from its JSON form (lists for tuples), as checkpoints and datasets store
    it; `fused_step`, a key some files hold (a setting of how the env ran, not of the task), is
    dropped."""
    data = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items() if k != "fused_step"}
    return EnvConfig(**data)


# Named scenes (module docstring): "paper", the default, and "tall", the earlier one.
SCENES = {
    "paper": EnvConfig(),
    "tall": EnvConfig(obstacle_height=0.50),
}
DEFAULT_SCENE = "paper"  # the scene of the paper, what every command runs unless told
EPISODE_ENDS = ("any_object", "true_goal")  # EnvConfig.end_at_any_goal True / False


# The ending rule of EnvConfig's default (`end_at_any_goal`).
DEFAULT_EPISODE_END = EPISODE_ENDS[0] if EnvConfig().end_at_any_goal else EPISODE_ENDS[1]


def scene_config(name: str, episode_end: str = DEFAULT_EPISODE_END) -> EnvConfig:
    """The `EnvConfig` of a named scene (`SCENES`) with an ending rule (`EPISODE_ENDS`)."""
    if name not in SCENES:
        raise ValueError(f"scene {name!r}: choose from {tuple(SCENES)}")
    if episode_end not in EPISODE_ENDS:
        raise ValueError(f"episode end {episode_end!r}: choose from {EPISODE_ENDS}")
    return SCENES[name].replace(end_at_any_goal=episode_end == "any_object")


def workspace_geometry(cfg: EnvConfig) -> tuple:
    """What reachability depends on: the workspace square, the plane's height, the IK's iterations."""
    return tuple(cfg.workspace_center), cfg.workspace_size, cfg.plane_height, cfg.ik_iterations


@functools.lru_cache(maxsize=64)
def _check_reachable(cfg: EnvConfig) -> None:
    """IK to a 5x5 grid over the workspace square: every point reachable, pointing down.

    The shipped scenes' workspaces are not checked here (and their IK program not compiled at
    every start): tests/test_env.py checks them on a finer grid."""
    if workspace_geometry(cfg) in {workspace_geometry(s) for s in SCENES.values()}:
        return
    (x0, y0), (x1, y1) = cfg.workspace_bounds()
    xy = np.stack(np.meshgrid(np.linspace(x0, x1, 5), np.linspace(y0, y1, 5)), -1).reshape(-1, 2)
    params = kinematics.ArmParams.from_model()
    _, residual = _grid_ik(params, jax.device_put(xy.astype(np.float32)), cfg.plane_height, cfg.ik_iterations)
    err = np.abs(np.asarray(residual)).max(-1)
    if not np.all(err < 2e-3):
        bad = xy[np.argmax(err)]
        raise ValueError(
            f"EnvConfig.workspace_center={cfg.workspace_center!r}, workspace_size={cfg.workspace_size!r}, "
            f"plane_height={cfg.plane_height!r}: the arm cannot reach ({bad[0]:.3f}, {bad[1]:.3f}) "
            f"pointing down (IK error {err.max():.3g})")


@functools.partial(jax.jit, static_argnums=(3,))
def _grid_ik(params, xy, plane_height, iterations):
    seed = jnp.asarray(UNTUCKED_QPOS, jnp.float32)
    return jax.vmap(lambda p: kinematics.solve_ik(
        params, p, plane_height, seed, kinematics.DLSGains(), iterations))(xy)
