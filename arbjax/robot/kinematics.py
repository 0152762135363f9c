"""Baxter arm kinematics: a compact chain FK read off the MJX model, Jacobians, DLS control, IK.

MJX stays the model and the reference: `ArmParams.from_model` reads every number of the chain
(body offsets and orientations, joint ranges, capsule geometry, the tool site) from the
`mjx.Model` built from our MJCF, and the tests hold `forward_kinematics` to MuJoCo C's
`mj_kinematics` and to `mjx.kinematics` within 1e-5. The hot loop uses this chain instead of
`mjx.kinematics` because a 7-link chain written out is a few dozen fused multiply-adds, where
the general MJX pass costs ~2.8 ms a call on the CPU (see benchmarks/env_throughput.py).
"""

from __future__ import annotations

import functools
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

ASSET = pathlib.Path(__file__).parents[1] / "assets" / "baxter_right_arm.xml"
JOINT_NAMES = ("s0", "s1", "e0", "e1", "w0", "w1", "w2")
# The bodies of the chain, from the fixed arm mount to the fixed hand.
CHAIN_BODIES = (
    "right_arm_mount",
    "right_upper_shoulder",
    "right_lower_shoulder",
    "right_upper_elbow",
    "right_lower_elbow",
    "right_upper_forearm",
    "right_lower_forearm",
    "right_wrist",
    "right_hand",
)
# The collision capsules of the arm: one per link plus the gripper.
CAPSULE_GEOMS = (
    "upper_shoulder",
    "lower_shoulder",
    "upper_elbow",
    "lower_elbow",
    "upper_forearm",
    "lower_forearm",
    "wrist",
    "gripper",
)


@functools.cache
def load_model() -> mujoco.MjModel:
    """The MuJoCo C model of the arm and scene (cached; treat it as read-only)."""
    return mujoco.MjModel.from_xml_path(str(ASSET))


@functools.cache
def load_mjx_model() -> mjx.Model:
    """The `mjx.Model` of `load_model()` (cached)."""
    return mjx.put_model(load_model())


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(q, dtype=np.float64))
    return mat.reshape(3, 3)


@struct.dataclass
class ArmParams:
    """Numbers of the kinematic chain, read from the model; a pytree of constants.

    Body i of `CHAIN_BODIES` sits at `body_pos[i]` in its parent's frame with orientation
    `body_rot[i]`; bodies whose `body_joint[i] >= 0` then turn about their local z axis by
    `q[body_joint[i]]`.
    """

    body_pos: jax.Array  # (9, 3) float32, offset of each chain body in its parent's frame
    body_rot: jax.Array  # (9, 3, 3) float32, fixed orientation of each body in its parent
    body_joint: tuple = struct.field(pytree_node=False)  # (9,) joint index or -1
    capsule_body: tuple = struct.field(pytree_node=False)  # (C,) chain index of each capsule
    capsule_a: jax.Array  # (C, 3) float32, capsule endpoint in its body frame
    capsule_b: jax.Array  # (C, 3) float32, other endpoint
    capsule_radius: jax.Array  # (C,) float32
    tool_pos: jax.Array  # (3,) float32, tool point in the hand frame
    joint_range: jax.Array  # (7, 2) float32, lower and upper limits

    @classmethod
    def from_model(cls, model: mjx.Model | mujoco.MjModel | None = None) -> ArmParams:
        """Reads the chain from an `mjx.Model` (or MuJoCo C model); default: our Baxter."""
        cmodel = load_model()
        model = cmodel if model is None else model
        body_pos = np.asarray(model.body_pos, np.float64)
        body_quat = np.asarray(model.body_quat, np.float64)
        geom_pos = np.asarray(model.geom_pos, np.float64)
        geom_quat = np.asarray(model.geom_quat, np.float64)
        geom_size = np.asarray(model.geom_size, np.float64)
        jnt_range = np.asarray(model.jnt_range, np.float64)
        bid = [mujoco.mj_name2id(cmodel, mujoco.mjtObj.mjOBJ_BODY, n) for n in CHAIN_BODIES]
        for parent, child in zip(bid[:-1], bid[1:]):
            if cmodel.body_parentid[child] != parent:
                raise ValueError(f"body {child} is not a child of {parent}: the chain is broken")
        body_joint = []
        for b in bid:
            nj = cmodel.body_jntnum[b]
            if nj == 0:
                body_joint.append(-1)
            else:
                jid = cmodel.body_jntadr[b]
                name = mujoco.mj_id2name(cmodel, mujoco.mjtObj.mjOBJ_JOINT, jid)
                if not np.allclose(cmodel.jnt_axis[jid], [0, 0, 1]) or np.any(cmodel.jnt_pos[jid]):
                    raise ValueError(f"joint {name} must turn about its body's z axis at the origin")
                body_joint.append(JOINT_NAMES.index(name))
        rots = np.stack([_quat_to_mat(body_quat[b]) for b in bid])
        cap_body, cap_a, cap_b, cap_r = [], [], [], []
        for g in CAPSULE_GEOMS:
            gid = mujoco.mj_name2id(cmodel, mujoco.mjtObj.mjOBJ_GEOM, g)
            if cmodel.geom_type[gid] != mujoco.mjtGeom.mjGEOM_CAPSULE:
                raise ValueError(f"geom {g} must be a capsule")
            cap_body.append(bid.index(cmodel.geom_bodyid[gid]))
            axis = _quat_to_mat(geom_quat[gid])[:, 2] * geom_size[gid, 1]
            cap_a.append(geom_pos[gid] - axis)
            cap_b.append(geom_pos[gid] + axis)
            cap_r.append(geom_size[gid, 0])
        sid = mujoco.mj_name2id(cmodel, mujoco.mjtObj.mjOBJ_SITE, "tool")
        if cmodel.site_bodyid[sid] != bid[-1]:
            raise ValueError("the tool site must be on the hand")
        jids = [mujoco.mj_name2id(cmodel, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_NAMES]
        def f32(x):  # placed as float32 without an XLA program (jnp.asarray compiles a conversion)
            return jax.device_put(np.asarray(x, np.float32))

        return cls(
            body_pos=f32(np.stack([body_pos[b] for b in bid])),
            body_rot=f32(rots),
            body_joint=tuple(body_joint),
            capsule_body=tuple(cap_body),
            capsule_a=f32(np.stack(cap_a)),
            capsule_b=f32(np.stack(cap_b)),
            capsule_radius=f32(np.asarray(cap_r)),
            tool_pos=f32(np.asarray(model.site_pos)[sid]),
            joint_range=f32(jnt_range[jids]),
        )


@struct.dataclass
class Kinematics:
    """World-frame poses of the chain for one configuration."""

    body_pos: jax.Array  # (9, 3) origins of the chain bodies
    body_rot: jax.Array  # (9, 3, 3) orientations of the chain bodies
    joint_axis: jax.Array  # (7, 3) world axis of each joint
    joint_pos: jax.Array  # (7, 3) world origin of each joint
    tool_pos: jax.Array  # (3,) tool point
    tool_rot: jax.Array  # (3, 3) hand orientation (its z axis is the tool axis)
    capsule_a: jax.Array  # (C, 3) capsule endpoints in the world
    capsule_b: jax.Array  # (C, 3)


def _mm(a: jax.Array, b: jax.Array) -> jax.Array:
    """a @ b (b a matrix or a vector) in full float32 on every platform (a GPU's default TF32
    moved the tool by up to 0.7 mm)."""
    return jnp.matmul(a, b, precision=jax.lax.Precision.HIGHEST)


def _turn_z(rot: jax.Array, angle: jax.Array) -> jax.Array:
    """rot @ Rz(angle), column by column: [c r0 + s r1, c r1 - s r0, r2]."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * rot[:, 0] + s * rot[:, 1], c * rot[:, 1] - s * rot[:, 0], rot[:, 2]], axis=1)


def forward_kinematics(params: ArmParams, qpos: jax.Array) -> Kinematics:
    """Chain FK: x_i = x_p + R_p p_i,  R_i = R_p R0_i Rz(q_j(i)).

    Args:
      params: the chain, from `ArmParams.from_model`.
      qpos: (7,) joint angles in radians, ordered as `JOINT_NAMES`.

    Returns:
      The world poses of every chain body, joint, capsule and the tool point.
    """
    pos = jnp.zeros(3, qpos.dtype)
    rot = jnp.eye(3, dtype=qpos.dtype)
    body_pos, body_rot, axes, origins = [], [], [], []
    for i, j in enumerate(params.body_joint):
        pos = pos + _mm(rot, params.body_pos[i])
        rot = _mm(rot, params.body_rot[i])
        if j >= 0:
            axes.append(rot[:, 2])
            origins.append(pos)
            rot = _turn_z(rot, qpos[j])
        body_pos.append(pos)
        body_rot.append(rot)
    body_pos = jnp.stack(body_pos)
    body_rot = jnp.stack(body_rot)
    cb = np.asarray(params.capsule_body)
    cap_rot, cap_pos = body_rot[cb], body_pos[cb]
    cap_a = cap_pos + _mm(cap_rot, params.capsule_a[:, :, None])[..., 0]
    cap_b = cap_pos + _mm(cap_rot, params.capsule_b[:, :, None])[..., 0]
    return Kinematics(
        body_pos=body_pos,
        body_rot=body_rot,
        joint_axis=jnp.stack(axes),
        joint_pos=jnp.stack(origins),
        tool_pos=body_pos[-1] + _mm(rot, params.tool_pos),
        tool_rot=rot,
        capsule_a=cap_a,
        capsule_b=cap_b,
    )


def from_poses(params: ArmParams, body_pos: jax.Array, body_rot: jax.Array, tool_pos: jax.Array,
               tool_rot: jax.Array) -> Kinematics:
    """The `Kinematics` that `forward_kinematics` returned with these body and tool poses,
    rebuilt from them without the chain (the same values): a hinge turns its body about the
    body's own z axis, so joint j's world axis is its body's z column and its origin the body's
    origin. The capsules are left out (zero-length, at the origin): the Jacobian and the DLS
    step do not read them.
    """
    bodies = np.asarray([i for i, j in enumerate(params.body_joint) if j >= 0])  # as forward_kinematics lists them
    caps = jnp.zeros((len(params.capsule_body), 3), body_pos.dtype)
    return Kinematics(body_pos=body_pos, body_rot=body_rot, joint_axis=body_rot[bodies, :, 2],
                      joint_pos=body_pos[bodies], tool_pos=tool_pos, tool_rot=tool_rot, capsule_a=caps,
                      capsule_b=caps)


def task_jacobian(kin: Kinematics) -> jax.Array:
    """The (5, 7) Jacobian of [tool linear velocity (x, y, z), angular velocity (x, y)].

    For a hinge j with world axis a_j through o_j: J_v = a_j x (p_tool - o_j), J_w = a_j.
    Yaw rate (angular z) is left out: the gripper's yaw is free in the task.
    """
    lin = jnp.cross(kin.joint_axis, kin.tool_pos - kin.joint_pos)  # (7, 3)
    return jnp.concatenate([lin.T, kin.joint_axis[:, :2].T], axis=0)


def pointing_error(tool_rot: jax.Array) -> jax.Array:
    """Rotation vector (x, y) that turns the tool axis to point straight down, small-angle form.

    e = z_tool x (0, 0, -1) = (-z_y, z_x, 0); zero when the tool points down.
    """
    z = tool_rot[:, 2]
    return jnp.stack([-z[1], z[0]])


@struct.dataclass
class DLSGains:
    """Gains of the damped-least-squares planar controller (all traced)."""

    damping: float = 0.05  # lambda of J^T (J J^T + lambda^2 I)^-1
    height_gain: float = 5.0  # 1/s, pulls the tool back to the plane height
    orientation_gain: float = 5.0  # 1/s, pulls the tool axis back to straight down
    posture_gain: float = 0.5  # 1/s, null-space pull toward the home posture
    max_joint_speed: float = 2.0  # rad/s, largest joint speed (scales dq down)
    limit_margin: float = 0.02  # rad kept between the joints and their limits


def dls_joint_velocity(
    params: ArmParams,
    kin: Kinematics,
    qpos: jax.Array,
    planar_velocity: jax.Array,
    plane_height: jax.Array,
    home_qpos: jax.Array,
    gains: DLSGains,
) -> jax.Array:
    """Joint velocity that moves the tool with `planar_velocity` on the plane, pointing down.

    dq = J^+ v* + (I - J^+ J) k_p (q_home - q), J^+ = J^T (J J^T + lambda^2 I)^-1, with
    v* = [v_x, v_y, k_z (z* - z), k_w e_x, k_w e_y]. The result is scaled so that no joint
    exceeds `max_joint_speed`, and components that would push a joint further into its limit
    margin are zeroed.
    """
    jac = task_jacobian(kin)
    target = jnp.concatenate(
        [
            planar_velocity,
            gains.height_gain * (plane_height - kin.tool_pos[2])[None],
            gains.orientation_gain * pointing_error(kin.tool_rot),
        ]
    )
    posture = gains.posture_gain * (home_qpos - qpos)
    # J^+ v* + (I - J^+ J) p = p + J^T (J J^T + lambda^2 I)^-1 (v* - J p): one 5x5 solve.
    gram = _mm(jac, jac.T) + gains.damping**2 * jnp.eye(5, dtype=jac.dtype)
    dq = posture + _mm(jac.T, spd_solve(gram, target - _mm(jac, posture)))
    lo = params.joint_range[:, 0] + gains.limit_margin
    hi = params.joint_range[:, 1] - gains.limit_margin
    dq = jnp.where((qpos <= lo) & (dq < 0) | (qpos >= hi) & (dq > 0), 0.0, dq)
    peak = jnp.max(jnp.abs(dq))
    return dq * jnp.minimum(1.0, gains.max_joint_speed / jnp.maximum(peak, 1e-9))


def spd_solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """Solves a x = b for a small symmetric positive-definite `a` by an unrolled Cholesky.

    Written out element by element so that XLA fuses it into the surrounding step (a
    `jnp.linalg.solve` is a separate LU library call, several kernels on the GPU).
    """
    return jnp.stack(cholesky_solve(a, b))


def cholesky_solve(a, b) -> list:
    """`spd_solve`'s unrolled Cholesky on anything indexed ``a[i][j]``, ``b[i]`` (arrays, or
    nested lists of scalars); x as a list."""
    n = len(b)
    low = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            acc = a[i][j] - sum(low[i][k] * low[j][k] for k in range(j))
            low[i][j] = jnp.sqrt(jnp.maximum(acc, 1e-12)) if i == j else acc / low[j][j]
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum(low[i][k] * y[k] for k in range(i))) / low[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(low[k][i] * x[k] for k in range(i + 1, n))) / low[i][i]
    return x


def integrate(params: ArmParams, qpos: jax.Array, dq: jax.Array, dt: float) -> jax.Array:
    """q + dq dt, clipped into the joint limits."""
    return jnp.clip(qpos + dq * dt, params.joint_range[:, 0], params.joint_range[:, 1])


def solve_ik(
    params: ArmParams,
    target_xy: jax.Array,
    plane_height: jax.Array,
    seed_qpos: jax.Array,
    gains: DLSGains,
    iterations: int = 60,
    step: float = 0.5,
) -> tuple[jax.Array, jax.Array]:
    """Joint angles that put the tool at (x, y, plane_height) pointing down, near `seed_qpos`.

    Damped Newton iterations on the 5-D task error with the same null-space posture term as
    the controller, inside joint limits.

    Returns:
      (qpos (7,), residual (5,)): the configuration and its final task error
      ([dx, dy, dz] in metres, pointing error in radians).
    """
    target = jnp.concatenate([target_xy, jnp.reshape(plane_height, (1,))])

    def residual(q):
        kin = forward_kinematics(params, q)
        return kin, jnp.concatenate([target - kin.tool_pos, pointing_error(kin.tool_rot)])

    def newton(q, posture, damping_sq):
        kin, err = residual(q)
        jac = task_jacobian(kin)
        gram = jac @ jac.T + damping_sq * jnp.eye(5, dtype=jac.dtype)
        pull = posture * (seed_qpos - q)
        dq = pull + jac.T @ spd_solve(gram, err - jac @ pull)
        return jnp.clip(q + step * dq, params.joint_range[:, 0], params.joint_range[:, 1])

    # A damped pseudo-inverse leaks the posture term into the task, so the posture pull is
    # only used to choose the branch (first half); the second half converges the task alone.
    # One loop whose iteration picks its half's constants: the Newton step is in the program
    # once, not once per half (a smaller program to compile, the same values).
    damping_sq = (gains.damping**2, 1e-3**2)

    def iteration(i, q):
        first = i < iterations // 2
        return newton(q, jnp.where(first, 0.1, 0.0), jnp.where(first, damping_sq[0], damping_sq[1]))

    q = jax.lax.fori_loop(0, iterations, iteration, seed_qpos)
    return q, residual(q)[1]
