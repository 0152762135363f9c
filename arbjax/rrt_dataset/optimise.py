"""Levenberg-Marquardt trajectory optimisation of a joint-space path (Gauss-Newton, batched).

The trajectory is T joint-space waypoints Q = (q_0, ..., q_{T-1}), q_t in R^7. Its cost is

    C(Q) = 1/2 sum_t ||w_s (q_{t+1} - q_t)||^2 + 1/2 sum_t ||r_t(q_t)||^2,

a smoothness term (finite-difference joint velocities) plus per-waypoint residuals

    r_t(q) = [ w_c max(0, m - d_c(q))                          every arm capsule c     (8)
               w_c max(0, m_g - (||xy_tool(q) - x_j|| - tol))  every other goal j != g (G)
               w_p (z_tool(q) - h)                             tool on the plane       (1)
               w_p e(q)                                        gripper pointing down   (2)
               w_q (q - q_home)                                posture                 (7)
               w_e [t = 0] (xy_tool(q) - x_start)
                 + w_e [t = T-1] (xy_tool(q) - x_goal)         endpoints               (2) ]

with d_c the env's own capsule clearance (`capsule_clearance`, the hinge on the signed
distance), m and m_g margins, tol the env's goal tolerance (the env ends an episode at ANY
goal, so the path keeps out of the other goals' reach discs), h the plane height, e the
pointing error of `kinematics.pointing_error` and q_home the env's start configuration. This
is the residual set of the Gauss-Newton trajectory optimiser the paper cites (Mainprice et
al. 2016, "Warping the workspace geometry with electric potentials for motion
optimization"), with the whole-arm capsules as its workspace body points.

The arm is redundant on the plane (the tool's yaw and the elbow are free), and the env's
controller resolves that with its own null-space pull toward `home_qpos`; the small posture
term w_q leans the optimiser the same way, but the two still differ (by ~0.6 rad summed over
the joints at the goal, typically), so the optimised joints are not what the env will do.
What carries over is the tool path, with the margins as slack; the env replay in
`dataset.py` is the final check. A larger w_q fights the clearance hinges and loses that
slack (w_q = 0.5 made 15% of the replays collide).

Every r_t depends on q_t alone, so J^T J is block-diagonal (7 x 7 blocks J_t^T J_t from
`jax.jacfwd` through the kinematics) plus the constant block-tridiagonal w_s^2 (L kron I_7) of
the smoothness term (L the path-graph Laplacian). The damped normal equations are solved by
block-tridiagonal elimination in O(T 7^3), not a dense (7T)^3 solve.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from arbjax import env as env_lib
from arbjax.robot import kinematics
from arbjax.rrt_dataset import rrt
from arbjax.rrt_dataset.config import DatasetConfig

# Bounds of the LM damping, so a long run of rejections or acceptances cannot overflow it.
DAMPING_MIN, DAMPING_MAX = 1e-6, 1e6


@struct.dataclass
class Problem:
    """What the trajectory must do: start, goal, obstacle, and the posture to stay near."""

    scene: env_lib.Scene
    goal_index: jax.Array  # () int32, which of the scene's goals to reach
    start_xy: jax.Array  # (2,) float32
    goal_xy: jax.Array  # (2,) float32, scene.goal_pos[goal_index]
    home_qpos: jax.Array  # (7,) float32, the env's start configuration


@struct.dataclass
class Result:
    """Output of `gauss_newton`."""

    qpos: jax.Array  # (T, 7) float32 optimised waypoints
    cost: jax.Array  # (I + 1,) float32 cost before the first and after every iteration
    accepted: jax.Array  # (I,) bool, whether each iteration's step was taken
    damping: jax.Array  # () float32 final lambda


def waypoint_residuals(
    env: env_lib.BaxterReach,
    config: DatasetConfig,
    problem: Problem,
    qpos: jax.Array,
    is_first: jax.Array,
    is_last: jax.Array,
) -> jax.Array:
    """r_t(q) of the module docstring for one waypoint.

    Args:
      env: the environment (arm, plane height, collision check).
      config: margin and weights.
      problem: start, goal, obstacle, home posture.
      qpos: (7,) configuration of the waypoint.
      is_first, is_last: () whether it is the first / last waypoint (float 0 or 1).

    Returns:
      (20 + G,) residuals: clearance hinges (8), other-goal hinges (G, zero for the own goal),
      height (1), pointing (2), posture (7), endpoint (2).
    """
    c = config
    kin = kinematics.forward_kinematics(env.arm, qpos)
    clearance = env.capsule_clearance(kin, problem.scene)
    xy = kin.tool_pos[:2]
    endpoint = is_first * (xy - problem.start_xy) + is_last * (xy - problem.goal_xy)
    return jnp.concatenate([
        c.weight_clearance * jnp.maximum(0.0, c.clearance_margin - clearance),
        c.weight_clearance * jnp.maximum(
            0.0, c.goal_margin - rrt.other_goal_gap(env, problem.scene, problem.goal_index, xy)),
        c.weight_plane * (kin.tool_pos[2:] - env.config.plane_height),
        c.weight_plane * kinematics.pointing_error(kin.tool_rot),
        c.weight_posture * (qpos - problem.home_qpos),
        c.weight_endpoint * endpoint,
    ])


def _endpoint_flags(num: int) -> tuple[jax.Array, jax.Array]:
    t = jnp.arange(num)
    return (t == 0).astype(jnp.float32), (t == num - 1).astype(jnp.float32)


def residuals(env: env_lib.BaxterReach, config: DatasetConfig, problem: Problem,
              qpos: jax.Array) -> jax.Array:
    """All residuals of C(Q) as one vector: [smoothness ((T-1) 7), waypoints (T (20 + G))].

    Args:
      qpos: (T, 7) waypoints.

    Returns:
      ((27 + G) T - 7,) residuals; C(Q) = 1/2 ||residuals||^2.
    """
    first, last = _endpoint_flags(qpos.shape[0])
    per_waypoint = jax.vmap(
        lambda q, f, e: waypoint_residuals(env, config, problem, q, f, e))(qpos, first, last)
    smooth = config.weight_smooth * jnp.diff(qpos, axis=0)
    return jnp.concatenate([smooth.ravel(), per_waypoint.ravel()])


def cost(env: env_lib.BaxterReach, config: DatasetConfig, problem: Problem,
         qpos: jax.Array) -> jax.Array:
    """C(Q) = 1/2 ||residuals(Q)||^2."""
    r = residuals(env, config, problem, qpos)
    return 0.5 * jnp.sum(r * r)


def solve_block_tridiagonal(diag: jax.Array, off: jax.Array, rhs: jax.Array) -> jax.Array:
    """Solves A x = b for SPD A with blocks D_t on the diagonal and c I off it.

    Block Thomas elimination: S_0 = D_0, y_0 = b_0, S_t = D_t - c^2 S_{t-1}^{-1},
    y_t = b_t - c S_{t-1}^{-1} y_{t-1}; then x_{T-1} = S_{T-1}^{-1} y_{T-1},
    x_t = S_t^{-1} (y_t - c x_{t+1}). The Schur complements S_t of an SPD matrix are SPD, so
    each inverse is an unrolled Cholesky (`kinematics.spd_solve`).

    Args:
      diag: (T, n, n) diagonal blocks D_t.
      off: () the scalar c of the off-diagonal blocks c I.
      rhs: (T, n) right-hand side b.

    Returns:
      (T, n) solution x.
    """
    n = diag.shape[-1]
    eye = jnp.eye(n, dtype=diag.dtype)

    def forward(carry, block):
        s_inv_prev, y_prev, first = carry
        d, b = block
        s = d - jnp.where(first, 0.0, off * off) * s_inv_prev
        y = b - jnp.where(first, 0.0, off) * (s_inv_prev @ y_prev)
        sol = kinematics.spd_solve(s, jnp.concatenate([eye, y[:, None]], axis=1))
        s_inv, s_inv_y = sol[:, :n], sol[:, n]
        return (s_inv, y, jnp.zeros((), bool)), (s_inv, s_inv_y)

    init = (jnp.zeros((n, n), diag.dtype), jnp.zeros(n, diag.dtype), jnp.ones((), bool))
    _, (s_inv, s_inv_y) = jax.lax.scan(forward, init, (diag, rhs))

    def backward(x_next, block):
        s_inv_t, s_inv_y_t = block
        x = s_inv_y_t - off * (s_inv_t @ x_next)
        return x, x

    x_last = s_inv_y[-1]
    _, xs = jax.lax.scan(backward, x_last, (s_inv[:-1], s_inv_y[:-1]), reverse=True)
    return jnp.concatenate([xs, x_last[None]], axis=0)


def _laplacian(qpos: jax.Array) -> jax.Array:
    """(L kron I) Q for the path graph: 2 q_t - q_{t-1} - q_{t+1}, one-sided at the ends."""
    d = jnp.diff(qpos, axis=0)
    return jnp.concatenate([-d[:1], d[:-1] - d[1:], d[-1:]], axis=0)


def normal_equations(
    env: env_lib.BaxterReach,
    config: DatasetConfig,
    problem: Problem,
    qpos: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Gauss-Newton normal equations of C at Q, in block-tridiagonal form.

    H = J^T J = blockdiag(J_t^T J_t + w_s^2 deg_t I) + offdiag(-w_s^2 I), with deg_t the
    number of neighbours of waypoint t (1 at the ends, else 2), and g = J^T r = grad C, where
    J_t = d r_t / d q_t comes from `jax.jacfwd` through the kinematics.

    Args:
      env, config, problem: as in `gauss_newton`.
      qpos: (T, 7) waypoints.

    Returns:
      (diagonal blocks (T, 7, 7), the scalar off-diagonal c = -w_s^2 (), gradient (T, 7)).
    """
    num = qpos.shape[0]
    first, last = _endpoint_flags(num)
    w2 = config.weight_smooth ** 2

    def point(q, f, e):
        r = waypoint_residuals(env, config, problem, q, f, e)
        return r, r

    jac, r = jax.vmap(jax.jacfwd(point, has_aux=True))(qpos, first, last)  # (T, R, 7), (T, R)
    grad = jnp.einsum("tri,tr->ti", jac, r) + w2 * _laplacian(qpos)
    degree = jnp.full(num, 2.0).at[0].set(1.0).at[-1].set(1.0)
    diag = (jnp.einsum("tri,trj->tij", jac, jac)
            + (w2 * degree)[:, None, None] * jnp.eye(7, dtype=jac.dtype))
    return diag, jnp.asarray(-w2, jnp.float32), grad


def gauss_newton(
    env: env_lib.BaxterReach,
    config: DatasetConfig,
    problem: Problem,
    qpos_init: jax.Array,
) -> Result:
    """Levenberg-Marquardt on C(Q), a step accepted only if it lowers the cost.

    Each iteration linearises r_t(q_t + d_t) ~ r_t + J_t d_t (`normal_equations`), solves

        (J^T J + w_s^2 (L kron I) + lambda I) d = -(J^T r + w_s^2 (L kron I) Q),

    tries Q' = clip(Q + d) into the joint limits and keeps it iff C(Q') < C(Q); lambda is
    multiplied by `damping_down` after an accepted step and by `damping_up` after a rejected
    one. C therefore never increases.

    Args:
      env: the environment.
      config: iterations, margin, weights, damping schedule.
      problem: start, goal, obstacle, home posture.
      qpos_init: (T, 7) initial waypoints (`initial_trajectory`).

    Returns:
      The optimised waypoints and the cost per iteration.
    """
    c = config
    lo, hi = env.arm.joint_range[:, 0], env.arm.joint_range[:, 1]
    eye = jnp.eye(7, dtype=jnp.float32)

    def iterate(carry, _):
        q, cost_q, damping = carry
        diag, off, grad = normal_equations(env, c, problem, q)
        step = solve_block_tridiagonal(diag + damping * eye, off, -grad)
        trial = jnp.clip(q + step, lo, hi)
        cost_trial = cost(env, c, problem, trial)
        accept = cost_trial < cost_q
        q = jnp.where(accept, trial, q)
        cost_q = jnp.where(accept, cost_trial, cost_q)
        damping = jnp.clip(damping * jnp.where(accept, c.damping_down, c.damping_up),
                           DAMPING_MIN, DAMPING_MAX)
        return (q, cost_q, damping), (cost_q, accept)

    cost0 = cost(env, c, problem, qpos_init)
    (q, _, damping), (costs, accepted) = jax.lax.scan(
        iterate, (qpos_init, cost0, jnp.float32(c.damping_init)), None, length=c.gn_iterations)
    return Result(qpos=q, cost=jnp.concatenate([cost0[None], costs]), accepted=accepted,
                  damping=damping)


def initial_trajectory(
    env: env_lib.BaxterReach,
    config: DatasetConfig,
    start_qpos: jax.Array,
    waypoints_xy: jax.Array,
) -> jax.Array:
    """Joint waypoints along a planar path: IK per waypoint, warm-started from the previous.

    Args:
      env: the environment.
      config: `init_ik_iterations`.
      start_qpos: (7,) configuration at the first waypoint (kept as is).
      waypoints_xy: (T, 2) planar waypoints, the first at the start.

    Returns:
      (T, 7) joint waypoints.
    """
    c = env.config
    gains = c.gains()

    def follow(qpos, xy):
        qpos, _ = kinematics.solve_ik(env.arm, xy, jnp.float32(c.plane_height), qpos, gains,
                                      config.init_ik_iterations, step=1.0)
        return qpos, qpos

    _, rest = jax.lax.scan(follow, start_qpos, waypoints_xy[1:])
    return jnp.concatenate([start_qpos[None], rest], axis=0)
