"""`DatasetConfig`: every setting of the RRT -> Gauss-Newton -> replay pipeline."""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """Settings of the dataset pipeline. Lengths in metres, angles in radians, speeds in m/s.

    The config is a frozen (hashable) dataclass that the jitted batch function closes over,
    so every field is static: changing one recompiles. That is the right trade here, since a
    dataset is generated once per config and nothing sweeps over these numbers under `vmap`;
    it also lets the config be written verbatim into the dataset's JSON header.

    Attributes:
      batch_size: Planning problems solved per compiled call (the vmapped batch).
      tree_size: Nodes N of each fixed-size RRT tree (the root included).
      rrt_iterations: RRT iterations; each adds at most one node.
      rrt_step: Longest edge of the tree (the steer distance).
      goal_bias: Probability that an RRT iteration steers toward the goal instead of a
        uniform sample of the workspace.
      edge_points: IK + clearance checks per edge, evenly spaced along it (the last one at
        the new node), so checks are `rrt_step / edge_points` apart.
      rrt_margin: Smallest arm-obstacle clearance (over all capsules) an RRT edge may have.
      rrt_goal_margin: Smallest gap an RRT edge keeps between the gripper and the other
        goals' reach discs (radius `goal_tolerance`): the env ends an episode at ANY goal.
      ik_iterations: Newton iterations of each warm-started IK along an RRT edge.
      sample_margin: RRT samples stay this far inside the workspace square.
      waypoints: Joint-space waypoints T of the optimised trajectory.
      init_ik_iterations: Newton iterations per waypoint of the IK that turns the resampled
        RRT path into the optimiser's initial joint trajectory.
      gn_iterations: Levenberg-Marquardt iterations of the trajectory optimiser.
      clearance_margin: Margin m of the hinge residual max(0, m - clearance) on every capsule.
      goal_margin: Margin m_g of the optimiser's hinge on the gripper's gap to the other
        goals' reach discs; larger than `rrt_goal_margin`, so the optimiser pushes the path
        away from them where the RRT left little room.
      weight_smooth: Weight of the finite-difference joint velocity residual.
      weight_clearance: Weight of the clearance hinge residuals.
      weight_plane: Weight of the tool-height and pointing residuals.
      weight_endpoint: Weight of the start and goal residuals (tool xy of first/last waypoint).
      weight_posture: Weight of the pull toward the env's home posture (the start IK); it
        leans the arm's redundancy the way the env's null-space controller pulls it. Kept
        small: larger values fight the clearance hinges (see `optimise`).
      damping_init: Initial LM damping lambda.
      damping_up: Factor on lambda after a rejected step (> 1).
      damping_down: Factor on lambda after an accepted step (in (0, 1)).
      speed: Gripper speed of the replayed trajectory; consecutive samples are
        `speed * env.config.dt` apart along the path. Must not exceed the env's max_speed.
      start_x_range, start_y_range: Where problems start (the paper's "random starting
        positions"): uniform over this box, which covers the workspace short of the goals, so
        that the sub-policy sees states off the env's own start box. None: the env's start box.
      replay_noise: DART (Laskey et al., 2017): the replay executes the tracking action plus
        Gaussian noise of this per-axis std (a multiple of the env's max_speed), and records
        the clean tracking action from the state the noise led to, so the data hold the
        expert's corrections from states around its path. 0: no noise.
    """

    batch_size: int = 256
    tree_size: int = 256
    rrt_iterations: int = 384
    rrt_step: float = 0.07
    goal_bias: float = 0.2
    edge_points: int = 4
    rrt_margin: float = 0.02
    rrt_goal_margin: float = 0.01
    ik_iterations: int = 2
    sample_margin: float = 0.02
    waypoints: int = 32
    init_ik_iterations: int = 10
    gn_iterations: int = 20
    clearance_margin: float = 0.03
    goal_margin: float = 0.025
    weight_smooth: float = 1.0
    weight_clearance: float = 30.0
    weight_plane: float = 30.0
    weight_endpoint: float = 30.0
    weight_posture: float = 0.1
    damping_init: float = 1e-2
    damping_up: float = 4.0
    damping_down: float = 0.3
    speed: float = 0.135
    start_x_range: tuple[float, float] | None = (0.21, 0.56)
    start_y_range: tuple[float, float] | None = (-0.59, -0.11)
    replay_noise: float = 0.3

    def replace(self, **kwargs: Any) -> DatasetConfig:
        return dataclasses.replace(self, **kwargs)

    def validate(self) -> DatasetConfig:
        """Checks every field; returns self.

        Raises:
          ValueError: naming the first bad field, its value and the rule it breaks.
        """
        for name in ("batch_size", "tree_size", "rrt_iterations", "edge_points",
                     "ik_iterations", "init_ik_iterations", "gn_iterations"):
            _int_at_least(self, name, 1)
        _int_at_least(self, "tree_size", 2)
        _int_at_least(self, "waypoints", 3)
        for name in ("rrt_step", "weight_smooth", "weight_clearance", "weight_plane",
                     "weight_endpoint", "damping_init", "speed"):
            _number(self, name, lambda v: v > 0, "must be finite and > 0")
        for name in ("rrt_margin", "rrt_goal_margin", "goal_margin", "sample_margin",
                     "clearance_margin", "weight_posture", "replay_noise"):
            _number(self, name, lambda v: v >= 0, "must be finite and >= 0")
        _number(self, "goal_bias", lambda v: 0 < v <= 1, "must be in (0, 1]")
        _number(self, "damping_up", lambda v: v > 1, "must be > 1")
        _number(self, "damping_down", lambda v: 0 < v < 1, "must be in (0, 1)")
        for name in ("start_x_range", "start_y_range"):
            r = getattr(self, name)
            if r is not None and not (isinstance(r, tuple) and len(r) == 2
                                      and all(isinstance(v, numbers.Real) and math.isfinite(v) for v in r)
                                      and r[0] <= r[1]):
                raise ValueError(f"DatasetConfig.{name}={r!r} is invalid: must be None or a finite (low, high) pair")
        return self

    def check_env(self, env_config: Any) -> DatasetConfig:
        """Checks the fields that depend on the env's `EnvConfig`; returns self.

        Raises:
          ValueError: if `speed` exceeds the env's max_speed, or a step of the replay is so
            long that it could jump over the goal tolerance.
        """
        if self.speed > env_config.max_speed:
            raise ValueError(
                f"DatasetConfig.speed={self.speed!r} exceeds EnvConfig.max_speed="
                f"{env_config.max_speed!r}: the env would clip the actions")
        if self.speed * env_config.dt >= env_config.goal_tolerance:
            raise ValueError(
                f"DatasetConfig.speed={self.speed!r} moves {self.speed * env_config.dt:.3f} m a "
                f"step, not less than EnvConfig.goal_tolerance={env_config.goal_tolerance!r}")
        half = env_config.workspace_size / 2
        (x0, y0), (x1, y1) = env_config.workspace_bounds()
        for name, lo, hi in (("start_x_range", x0, x1), ("start_y_range", y0, y1)):
            r = getattr(self, name)
            if r is not None and (r[0] < lo or r[1] > hi):
                raise ValueError(f"DatasetConfig.{name}={r!r} leaves the workspace range {(lo, hi)}")
        if self.sample_margin >= half:
            raise ValueError(
                f"DatasetConfig.sample_margin={self.sample_margin!r} leaves no workspace to "
                f"sample (half-size {half!r})")
        return self


def default_config() -> DatasetConfig:
    """The settings used for the 24K-trajectory dataset."""
    return DatasetConfig()


def _int_at_least(cfg: DatasetConfig, name: str, low: int) -> None:
    v = getattr(cfg, name)
    if not isinstance(v, numbers.Integral) or isinstance(v, bool) or v < low:
        raise ValueError(f"DatasetConfig.{name}={v!r} is invalid: must be an integer >= {low}")


def _number(cfg: DatasetConfig, name: str, ok: Any, why: str) -> None:
    v = getattr(cfg, name)
    if (not isinstance(v, numbers.Real) or isinstance(v, bool) or not math.isfinite(v)
            or not ok(v)):
        raise ValueError(f"DatasetConfig.{name}={v!r} is invalid: {why}")
