"""`DatasetConfig`: every setting of the RRT -> Gauss-Newton -> replay pipeline."""

from __future__ import annotations

import dataclasses
from typing import Any

from arbjax._validate import Fields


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
        check = Fields(self)
        # Sizes and loop counts the programs hold as int32.
        check.integer("batch_size", "rrt_iterations", "edge_points", "ik_iterations",
                      "init_ik_iterations", "gn_iterations", low=1, high=2**31 - 1)
        check.integer("tree_size", low=2, high=2**31 - 1)
        check.integer("waypoints", low=3, high=2**31 - 1)
        check.number("rrt_step", "weight_smooth", "weight_clearance", "weight_plane",
                     "weight_endpoint", "damping_init", "speed", low=0, open_low=True)
        check.number("rrt_margin", "rrt_goal_margin", "goal_margin", "sample_margin",
                     "clearance_margin", "weight_posture", "replay_noise", low=0)
        check.number("goal_bias", low=0, high=1, open_low=True)
        check.number("damping_up", low=1, open_low=True)
        check.number("damping_down", low=0, high=1, open_low=True, open_high=True)
        check.pair("start_x_range", "start_y_range", optional=True)
        return self

    def check_env(self, env_config: Any) -> DatasetConfig:
        """Checks the fields that depend on the env's `EnvConfig`; returns self.

        Raises:
          ValueError: if `speed` exceeds the env's max_speed, or a step of the replay is so
            long that it could jump over the goal tolerance.
        """
        check = Fields(self)
        if self.speed > env_config.max_speed:
            check.fail("speed", f"exceeds EnvConfig.max_speed={env_config.max_speed!r}: the env would clip the actions")
        if self.speed * env_config.dt >= env_config.goal_tolerance:
            check.fail("speed", f"moves {self.speed * env_config.dt:.3f} m a step, not less than "
                                f"EnvConfig.goal_tolerance={env_config.goal_tolerance!r}")
        half = env_config.workspace_size / 2
        (x0, y0), (x1, y1) = env_config.workspace_bounds()
        for name, lo, hi in (("start_x_range", x0, x1), ("start_y_range", y0, y1)):
            r = getattr(self, name)
            if r is not None and (r[0] < lo or r[1] > hi):
                check.fail(name, f"leaves the workspace range {(lo, hi)}")
        if self.sample_margin >= half:
            check.fail("sample_margin", f"leaves no workspace to sample (half-size {half!r})")
        return self


def default_config() -> DatasetConfig:
    """The settings used for the 24K-trajectory dataset."""
    return DatasetConfig()
