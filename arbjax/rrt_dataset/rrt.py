"""A fixed-size RRT in the task plane, checked with the whole arm's capsule clearance.

Why the task plane and not joint space: the env's action and the sub-policy's state are the
gripper's planar position (Sec. IV-B), and the env's controller keeps the tool on the plane
pointing down, so the arm lives on a 2-D manifold of gripper positions (plus the redundancy
that the controller's null-space term settles). A tree over (x, y) covers that manifold with a
few dozen nodes, where a 7-D joint-space tree would need many more and its edges would leave
the plane. The arm is not ignored: every node stores the joint configuration found by IK
warm-started from its parent, and an edge is valid only if IK along it, chained point to point
the way the controller moves the arm, keeps every arm capsule `rrt_margin` away from the
obstacle (the env's own `capsule_clearance`). The forearm's reach is what makes the +y side of
the obstacle need the wider berth.

Everything has fixed shapes (a tree of N nodes, a mask `index < count`, brute-force nearest
neighbour over the array) so that `jax.vmap` solves thousands of problems in one call.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from arbjax import env as env_lib
from arbjax.robot import kinematics
from arbjax.rrt_dataset.config import DatasetConfig

# Largest IK task error (metres / radians) an RRT node may have: farther means unreachable.
IK_TOLERANCE = 2e-3


@struct.dataclass
class Tree:
    """A fixed-size RRT; slots `count` and beyond are unused."""

    xy: jax.Array  # (N, 2) float32 node positions on the plane
    qpos: jax.Array  # (N, 7) float32 arm configuration at each node (IK from the parent)
    parent: jax.Array  # (N,) int32 parent index; the root (0) is its own parent
    count: jax.Array  # () int32 nodes in use
    goal_node: jax.Array  # () int32 index of the node at the goal, -1 until found


@struct.dataclass
class Plan:
    """A planned path, root first, padded with its last node to the tree size."""

    tree: Tree
    path_xy: jax.Array  # (N, 2) float32
    path_qpos: jax.Array  # (N, 7) float32
    num_nodes: jax.Array  # () int32 path nodes before the padding
    found: jax.Array  # () bool, whether the tree reached the goal


def other_goal_gap(env: env_lib.BaxterReach, scene: env_lib.Scene, goal_index: jax.Array,
                   xy: jax.Array) -> jax.Array:
    """(G,) how far the gripper at `xy` is outside each other goal's reach disc.

    The env ends an episode when the gripper comes within `goal_tolerance` of ANY goal, so a
    path to goal g must keep ||xy - x_j|| - goal_tolerance > 0 for every j != g; the entry of
    goal g itself is +inf.
    """
    gap = jnp.sqrt(jnp.sum((scene.goal_pos - xy) ** 2, -1) + 1e-12) - env.config.goal_tolerance
    return jnp.where(jnp.arange(scene.goal_pos.shape[0]) == goal_index, jnp.inf, gap)


def check_edge(
    env: env_lib.BaxterReach,
    scene: env_lib.Scene,
    goal_index: jax.Array,
    qpos_from: jax.Array,
    xy_from: jax.Array,
    xy_to: jax.Array,
    num_points: int,
    ik_iterations: int,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Walks the arm along a planar segment by chained IK and measures its clearance.

    Points x_k = x_from + (k / K) (x_to - x_from), k = 1..K; the IK of x_k starts from the
    configuration found at x_{k-1} (`qpos_from` for k = 1), which is how the env's controller
    carries the arm's redundancy along a path. Along the way it records the smallest gap of
    every arm capsule to the obstacle (the env's `capsule_clearance`) and of the gripper to
    the other goals' reach discs (`other_goal_gap`).

    Args:
      env: the environment (its arm, plane height and collision check).
      scene: obstacle and goal placement.
      goal_index: () the goal of the problem (the others are to be avoided).
      qpos_from: (7,) configuration at `xy_from`.
      xy_from, xy_to: (2,) endpoints of the segment.
      num_points: K.
      ik_iterations: Newton iterations per point.

    Returns:
      (qpos (7,) at `xy_to`, smallest arm clearance over the K points (), smallest
      other-goal gap over the K points (), largest IK task error over the K points ()).
    """
    c = env.config
    gains = c.gains()
    fractions = jnp.arange(1, num_points + 1, dtype=jnp.float32) / num_points

    def walk(qpos, fraction):
        xy = xy_from + fraction * (xy_to - xy_from)
        qpos, residual = kinematics.solve_ik(
            env.arm, xy, jnp.float32(c.plane_height), qpos, gains, ik_iterations, step=1.0)
        kin = kinematics.forward_kinematics(env.arm, qpos)
        return qpos, (jnp.min(env.capsule_clearance(kin, scene)),
                      jnp.min(other_goal_gap(env, scene, goal_index, xy)),
                      jnp.max(jnp.abs(residual)))

    qpos, (clearance, goal_gap, error) = jax.lax.scan(walk, qpos_from, fractions)
    return qpos, jnp.min(clearance), jnp.min(goal_gap), jnp.max(error)


def plan(
    env: env_lib.BaxterReach,
    scene: env_lib.Scene,
    start_qpos: jax.Array,
    start_xy: jax.Array,
    goal_index: jax.Array,
    key: jax.Array,
    config: DatasetConfig,
) -> Plan:
    """RRT (LaValle 1998) with goal bias, in the task plane, for one problem.

    Each of `rrt_iterations` iterations draws x_s = goal with probability `goal_bias`, else
    uniformly in the workspace square shrunk by `sample_margin`; takes the nearest node
    x_n = argmin_i ||x_i - x_s|| (brute force over the valid slots); steers
    x_new = x_n + min(1, d / ||x_s - x_n||) (x_s - x_n) with d = `rrt_step`; and adds x_new
    with parent n if `check_edge` finds, all along the edge, reachable IK, every arm capsule at
    least `rrt_margin` from the obstacle and the gripper at least `rrt_goal_margin` outside
    the other goals' reach discs. The goal is reached when x_new is the goal itself (a
    goal-biased step shorter than d); the tree then stops growing. All problems of a `vmap`
    run all iterations; a tree that is done or full just stops changing.

    Args:
      env: the environment.
      scene: obstacle and goal placement.
      start_qpos: (7,) arm configuration at the start (the env's reset IK).
      start_xy: (2,) gripper position at the start.
      goal_index: () which of the scene's goals to reach (the others are avoided).
      key: PRNG key for the samples.
      config: tree size, iterations, step, goal bias, margins.

    Returns:
      The tree and the path from the root to the goal node (if found).
    """
    cfg = config
    n = cfg.tree_size
    goal_xy = scene.goal_pos[goal_index]
    (x0, y0), (x1, y1) = env.config.workspace_bounds()
    inner_lo = jnp.array([x0, y0], jnp.float32) + cfg.sample_margin
    inner_hi = jnp.array([x1, y1], jnp.float32) - cfg.sample_margin
    lo, hi = jnp.array([x0, y0], jnp.float32), jnp.array([x1, y1], jnp.float32)
    tree = Tree(
        xy=jnp.zeros((n, 2), jnp.float32).at[0].set(start_xy),
        qpos=jnp.broadcast_to(start_qpos, (n, 7)).astype(jnp.float32),
        parent=jnp.zeros(n, jnp.int32),
        count=jnp.ones((), jnp.int32),
        goal_node=jnp.full((), -1, jnp.int32),
    )
    slots = jnp.arange(n)

    def grow(tree: Tree, key: jax.Array) -> tuple[Tree, None]:
        key_bias, key_point = jax.random.split(key)
        uniform = jax.random.uniform(key_point, (2,), minval=inner_lo, maxval=inner_hi)
        sample = jnp.where(jax.random.uniform(key_bias) < cfg.goal_bias, goal_xy, uniform)
        dist2 = jnp.where(slots < tree.count, jnp.sum((tree.xy - sample) ** 2, -1), jnp.inf)
        near = jnp.argmin(dist2)
        delta = sample - tree.xy[near]
        dist = jnp.sqrt(jnp.sum(delta * delta) + 1e-12)
        new = tree.xy[near] + delta * jnp.minimum(1.0, cfg.rrt_step / dist)
        qpos, clearance, goal_gap, error = check_edge(
            env, scene, goal_index, tree.qpos[near], tree.xy[near], new, cfg.edge_points,
            cfg.ik_iterations)
        ok = ((clearance >= cfg.rrt_margin) & (goal_gap >= cfg.rrt_goal_margin)
              & (error < IK_TOLERANCE) & jnp.all(new >= lo) & jnp.all(new <= hi)
              & (tree.count < n) & (tree.goal_node < 0))
        at_goal = ok & (jnp.sum((new - goal_xy) ** 2) < 1e-10)
        slot = jnp.minimum(tree.count, n - 1)
        tree = Tree(
            xy=tree.xy.at[slot].set(jnp.where(ok, new, tree.xy[slot])),
            qpos=tree.qpos.at[slot].set(jnp.where(ok, qpos, tree.qpos[slot])),
            parent=tree.parent.at[slot].set(jnp.where(ok, near, tree.parent[slot]).astype(jnp.int32)),
            count=tree.count + ok.astype(jnp.int32),
            goal_node=jnp.where(at_goal, slot, tree.goal_node).astype(jnp.int32),
        )
        return tree, None

    tree, _ = jax.lax.scan(grow, tree, jax.random.split(key, cfg.rrt_iterations))
    return extract_path(tree)


def extract_path(tree: Tree) -> Plan:
    """Follows the parents from the goal node back to the root (node 0).

    The ancestors a_0 = goal, a_{k+1} = parent(a_k) reach the root after `depth` steps and
    then stay there; the path is a_depth, ..., a_0, padded with a_0. Without a goal node the
    path is the root alone.
    """
    n = tree.xy.shape[0]
    found = tree.goal_node >= 0
    end = jnp.where(found, tree.goal_node, 0)
    _, ancestors = jax.lax.scan(lambda node, _: (tree.parent[node], node), end, None, length=n)
    depth = jnp.sum(ancestors != 0).astype(jnp.int32)
    index = ancestors[jnp.clip(depth - jnp.arange(n), 0, n - 1)]
    return Plan(tree=tree, path_xy=tree.xy[index], path_qpos=tree.qpos[index],
                num_nodes=depth + 1, found=found)


def points_at_arclength(points: jax.Array, arclength: jax.Array) -> jax.Array:
    """Points of the polyline through `points` at the given distances along it.

    With cumulative lengths s_0 = 0, s_{i+1} = s_i + ||p_{i+1} - p_i||, a distance s in
    [s_i, s_{i+1}] maps to p_i + (s - s_i) / (s_{i+1} - s_i) (p_{i+1} - p_i); distances are
    clipped to [0, s_last]. Repeated points (zero-length segments) are skipped.

    Args:
      points: (P, 2) polyline vertices, P >= 2.
      arclength: (M,) distances along it.

    Returns:
      (M, 2) points.
    """
    seg = _segment_lengths(points)
    cum = jnp.concatenate([jnp.zeros(1, seg.dtype), jnp.cumsum(seg)])
    s = jnp.clip(arclength, 0.0, cum[-1])
    i = jnp.clip(jnp.searchsorted(cum, s, side="right") - 1, 0, points.shape[0] - 2)
    frac = jnp.clip((s - cum[i]) / jnp.maximum(seg[i], 1e-9), 0.0, 1.0)
    return points[i] + frac[:, None] * (points[i + 1] - points[i])


def _segment_lengths(points: jax.Array) -> jax.Array:
    # Exactly 0 for repeated points (the padding of a path), with a finite gradient there.
    squared = jnp.sum(jnp.diff(points, axis=0) ** 2, -1)
    return jnp.where(squared > 1e-16, jnp.sqrt(jnp.maximum(squared, 1e-16)), 0.0)


def path_length(points: jax.Array) -> jax.Array:
    """Length of the polyline through (P, 2) `points`."""
    return jnp.sum(_segment_lengths(points))


def resample(points: jax.Array, num: int) -> jax.Array:
    """`num` points evenly spaced by arc length along the polyline, both ends included."""
    return points_at_arclength(points, jnp.linspace(0.0, 1.0, num) * path_length(points))
