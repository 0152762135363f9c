"""The arm's part of `BaxterReach.step` as one Pallas (Triton) kernel on a GPU.

On a GPU the sequential training loop is bound by how many kernels a step launches, not by
arithmetic (`benchmarks/step_breakdown.py`). XLA compiles the arm's part of the step - the
action's clip, the damped-least-squares joint velocity at the pose the last step wrote, the
integration, the chain's forward kinematics at the new angles, the capsules' clearance from the
obstacle and the observation's geometry - into about twenty kernels for the paper's task
(`benchmarks/aot_kernels.py`): its small (3,), (3, 3), (5, 7) arrays have different shapes, and
XLA fuses only what shares one. Here the same arithmetic is written out scalar by scalar (the
chain's constant offsets and rotations folded in: most of their entries are 0 or +-1) and runs
as one kernel, one program per environment under `vmap`.

`EnvConfig.fused_step`: ``"off"`` (default) runs XLA's ops (:mod:`arbjax.kinematics`);
``"on"`` this kernel on CUDA GPUs and XLA's ops elsewhere; ``"interpret"`` the kernel in
Pallas' interpreter on any platform (its arithmetic as XLA ops; how the tests compare it with
``"off"``). The two agree to float32 rounding (the kernel contracts multiply-adds in another
order), not bit for bit.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from arbjax import geometry
from arbjax import kinematics as kin_lib

# Scalars are jax values (traced, or Triton values inside the kernel) or Python floats, which
# stand for constants known when the step is traced (the chain's numbers) and fold away.


def _is(x: Any, value: float) -> bool:
    return isinstance(x, float) and x == value


def _mul(a, b):
    if _is(a, 0.0) or _is(b, 0.0):
        return 0.0
    if _is(a, 1.0):
        return b
    if _is(b, 1.0):
        return a
    if _is(a, -1.0):
        return _neg(b)
    if _is(b, -1.0):
        return _neg(a)
    return a * b


def _neg(a):
    return -a if not isinstance(a, float) else -a + 0.0


def _add(a, b):
    if _is(a, 0.0):
        return b
    if _is(b, 0.0):
        return a
    return a + b


def _sub(a, b):
    return _add(a, _neg(b))


def _sum(terms):
    out = 0.0
    for t in terms:
        out = _add(out, t)
    return out


def _const(x) -> float:
    """A chain constant as a Python float of float32 value (what the arrays hold)."""
    return float(np.float32(x))


class _Chain(NamedTuple):
    """The chain's numbers as Python floats (``kinematics.ArmParams``, concrete)."""

    body_pos: list  # [body][3]
    body_rot: list  # [body][3][3]
    body_joint: tuple
    capsule_body: tuple
    capsule_a: list  # [capsule][3]
    capsule_b: list
    capsule_radius: list
    tool_pos: list
    joint_range: list  # [joint][2]

    @classmethod
    def of(cls, arm: kin_lib.ArmParams) -> _Chain:
        try:
            f = {k: np.asarray(getattr(arm, k), np.float32).tolist() for k in (
                "body_pos", "body_rot", "capsule_a", "capsule_b", "capsule_radius", "tool_pos", "joint_range")}
        except jax.errors.TracerArrayConversionError as err:
            raise ValueError("fused_env: the arm's parameters must be concrete (closed over, not traced)") from err
        return cls(body_joint=tuple(arm.body_joint), capsule_body=tuple(arm.capsule_body), **f)


def _matvec(rot, v):
    """rot @ v, rot a [3][3] of scalars, v three floats."""
    return [_sum(_mul(rot[r][k], v[k]) for k in range(3)) for r in range(3)]


def _matmat(rot, m):
    return [[_sum(_mul(rot[r][k], m[k][c]) for k in range(3)) for c in range(3)] for r in range(3)]


def forward_kinematics(chain: _Chain, q: list) -> dict[str, Any]:
    """`kinematics.forward_kinematics` on scalars: the bodies' poses, the tool's and the capsules'."""
    pos = [0.0, 0.0, 0.0]
    rot = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    bodies = []
    for i, j in enumerate(chain.body_joint):
        pos = [_add(p, o) for p, o in zip(pos, _matvec(rot, chain.body_pos[i]))]
        rot = _matmat(rot, chain.body_rot[i])
        if j >= 0:  # rot @ Rz(q_j): columns [c r0 + s r1, c r1 - s r0, r2]
            c, s = jnp.cos(q[j]), jnp.sin(q[j])
            rot = [[_add(_mul(c, row[0]), _mul(s, row[1])), _sub(_mul(c, row[1]), _mul(s, row[0])), row[2]]
                   for row in rot]
        bodies.append((pos, rot))
    caps = []
    for k, b in enumerate(chain.capsule_body):
        p, r = bodies[b]
        caps.append(([_add(x, y) for x, y in zip(p, _matvec(r, chain.capsule_a[k]))],
                     [_add(x, y) for x, y in zip(p, _matvec(r, chain.capsule_b[k]))]))
    tool = [_add(x, y) for x, y in zip(bodies[-1][0], _matvec(rot, chain.tool_pos))]
    return {"bodies": bodies, "tool_pos": tool, "tool_rot": rot, "capsules": caps}


def dls_joint_velocity(chain: _Chain, axes, origins, tool_pos, tool_rot, q, v, plane_height: float, home,
                       gains: kin_lib.DLSGains) -> list:
    """`kinematics.dls_joint_velocity` on scalars, from the joints' world axes and origins."""
    jac = [[None] * len(q) for _ in range(5)]
    for j, (a, o) in enumerate(zip(axes, origins, strict=True)):
        d = [_sub(t, x) for t, x in zip(tool_pos, o)]
        jac[0][j] = _sub(_mul(a[1], d[2]), _mul(a[2], d[1]))
        jac[1][j] = _sub(_mul(a[2], d[0]), _mul(a[0], d[2]))
        jac[2][j] = _sub(_mul(a[0], d[1]), _mul(a[1], d[0]))
        jac[3][j], jac[4][j] = a[0], a[1]
    target = [v[0], v[1], gains.height_gain * (plane_height - tool_pos[2]),
              gains.orientation_gain * _neg(tool_rot[1][2]), gains.orientation_gain * tool_rot[0][2]]
    posture = [gains.posture_gain * (h - x) for h, x in zip(home, q)]
    rhs = [_sub(target[i], _sum(_mul(jac[i][j], posture[j]) for j in range(len(q)))) for i in range(5)]
    gram = [[_add(_sum(_mul(jac[i][j], jac[k][j]) for j in range(len(q))), gains.damping**2 if i == k else 0.0)
             for k in range(5)] for i in range(5)]
    x = kin_lib.cholesky_solve(gram, rhs)
    dq = [_add(posture[j], _sum(_mul(jac[i][j], x[i]) for i in range(5))) for j in range(len(q))]
    out, peak = [], 0.0
    for j, (lo, hi) in enumerate(chain.joint_range):
        margin = np.float32(gains.limit_margin)
        lo, hi = float(np.float32(lo) + margin), float(np.float32(hi) - margin)
        blocked = ((q[j] <= lo) & (dq[j] < 0)) | ((q[j] >= hi) & (dq[j] > 0))
        out.append(jnp.where(blocked, 0.0, dq[j]))
        peak = jnp.maximum(peak, jnp.abs(out[-1]))
    scale = jnp.minimum(1.0, gains.max_joint_speed / jnp.maximum(peak, 1e-9))
    return [d * scale for d in out]


def _dot3(a, b):
    return _sum(_mul(x, y) for x, y in zip(a, b))


def segment_distance(p1, q1, p2, q2):
    """`geometry.segment_segment_distance` on scalars (three per point; the same clamps)."""
    d1 = [_sub(b, a) for a, b in zip(p1, q1)]
    d2 = [_sub(b, a) for a, b in zip(p2, q2)]
    r = [_sub(a, b) for a, b in zip(p1, p2)]
    s, t_clamped = geometry.closest_parameters(_dot3(d1, d1), _dot3(d1, d2), _dot3(d1, r), _dot3(d2, d2), _dot3(d2, r))
    delta = [_sub(_add(x1, _mul(u1, s)), _add(x2, _mul(u2, t_clamped))) for x1, u1, x2, u2 in zip(p1, d1, p2, d2)]
    return jnp.sqrt(_dot3(delta, delta) + 1e-18)


class RowLayout(NamedTuple):
    """Where the kernel's inputs lie in the one float32 row the environment carries for it
    (`State.info["arm"]`, written by the reset and by every step): one operand, so the
    training loop hands the kernel one slice of its carried state, not one per field."""

    joints: int
    bodies: int  # the MJX data's, the world body first
    goals: int

    @property
    def fields(self) -> tuple[tuple[str, int], ...]:
        j, b, g = self.joints, self.bodies, self.goals
        return (("qpos", j), ("xpos", 3 * b), ("xmat", 9 * b), ("site_xpos", 3), ("site_xmat", 9), ("home_qpos", j),
                ("obstacle_pos", 2), ("obstacle_radius", 1), ("goal_pos", 2 * g))

    def offset(self, name: str) -> int:
        at = 0
        for field, size in self.fields:
            if field == name:
                return at
            at += size
        raise KeyError(name)

    @property
    def size(self) -> int:
        return sum(size for _, size in self.fields)


def row_layout(env) -> RowLayout:
    return RowLayout(joints=len(env.arm.joint_range), bodies=len(env.arm.body_joint) + 1, goals=env.config.num_goals)


def pack_row(env, data, home_qpos: jax.Array, scene) -> jax.Array:
    """The row `arm_step` reads: the MJX data's chain poses, the home posture and the scene."""
    values = {"qpos": data.qpos, "xpos": data.xpos, "xmat": data.xmat, "site_xpos": data.site_xpos[:1],
              "site_xmat": data.site_xmat[:1], "home_qpos": home_qpos, "obstacle_pos": scene.obstacle_pos,
              "obstacle_radius": scene.obstacle_radius, "goal_pos": scene.goal_pos}
    layout = row_layout(env)
    parts = [jnp.reshape(jnp.asarray(values[name], jnp.float32), (size,)) for name, size in layout.fields]
    return jnp.concatenate(parts)


class StepOut(NamedTuple):
    """What the kernel returns for one environment (shapes as `BaxterReach.step` uses them)."""

    row: jax.Array  # (layout.size,) the next step's row
    qpos: jax.Array  # (7,)
    qvel: jax.Array  # (7,) the joint velocity applied
    xpos: jax.Array  # (10, 3) the MJX data's body positions (world body first)
    xmat: jax.Array  # (10, 3, 3)
    site_xpos: jax.Array  # (1, 3) the tool
    site_xmat: jax.Array  # (1, 3, 3)
    # The observation's geometry (`BaxterReach._observe`), each its own buffer (no slices after).
    gripper_pos: jax.Array  # (2,)
    gripper_vel: jax.Array  # (2,)
    rot: jax.Array  # (2,)
    goal_dist: jax.Array  # (goals,)
    obstacle_dist: jax.Array  # (1,)
    arm_clearance: jax.Array  # (1,)


def _value(x):
    return jnp.float32(x) if isinstance(x, float) else x


def _kernel(env, chain: _Chain, layout: RowLayout, unit: bool, row_ref, action_ref, row_out, q_out, dq_out,
            xpos_out, xmat_out, tool_pos_out, tool_rot_out, pos_out, vel_out, rot_out, goal_dist_out,
            obstacle_dist_out, clearance_out):
    c = env.config
    n_joints, n_goals = layout.joints, layout.goals

    def read(name, i=0):
        return row_ref[layout.offset(name) + i]

    def write(name, i, x):
        row_out[layout.offset(name) + i] = _value(x)

    q = [read("qpos", j) for j in range(n_joints)]
    # The action, clipped as BaxterReach.step clips it (non-finite entries are 0).
    v = [jnp.where(jnp.abs(x) < jnp.inf, x, 0.0) for x in (action_ref[0], action_ref[1])]
    if unit:  # `step_unit`'s command: its norm clipped to 1 (users.clip_norm), then max_speed * it
        sq = v[0] * v[0] + v[1] * v[1]
        over = sq > 1.0
        scale = jnp.where(over, jax.lax.rsqrt(jnp.where(over, sq, 1.0)), 1.0)
        v = [_const(c.max_speed) * (x * scale) for x in v]
    speed = jnp.sqrt(v[0] * v[0] + v[1] * v[1] + 1e-12)
    v = [x * jnp.minimum(1.0, c.max_speed / speed) for x in v]
    # The joints' axes and origins at qpos: the bodies' z columns and origins the last step wrote.
    axes, origins = [], []
    for i, j in enumerate(chain.body_joint):
        if j >= 0:
            axes.append([read("xmat", 9 * (i + 1) + 3 * r + 2) for r in range(3)])
            origins.append([read("xpos", 3 * (i + 1) + r) for r in range(3)])
    tool = [read("site_xpos", r) for r in range(3)]
    tool_rot = [[read("site_xmat", 3 * r + k) for k in range(3)] for r in range(3)]
    home = [read("home_qpos", j) for j in range(n_joints)]
    dq = dls_joint_velocity(chain, axes, origins, tool, tool_rot, q, v, _const(c.plane_height), home, c.gains())
    q_next = [jnp.clip(x + d * c.dt, _const(lo), _const(hi)) for x, d, (lo, hi) in zip(q, dq, chain.joint_range)]
    fk = forward_kinematics(chain, q_next)
    for j in range(n_joints):
        q_out[j] = q_next[j]
        dq_out[j] = dq[j]
        write("qpos", j, q_next[j])
        write("home_qpos", j, home[j])
    poses = [([0.0, 0.0, 0.0], [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])] + fk["bodies"]  # world first
    for i, (pos, rot) in enumerate(poses):
        for r in range(3):
            xpos_out[i, r] = _value(pos[r])
            write("xpos", 3 * i + r, pos[r])
            for k in range(3):
                xmat_out[i, r, k] = _value(rot[r][k])
                write("xmat", 9 * i + 3 * r + k, rot[r][k])
    for r in range(3):
        tool_pos_out[0, r] = fk["tool_pos"][r]
        write("site_xpos", r, fk["tool_pos"][r])
        for k in range(3):
            tool_rot_out[0, r, k] = fk["tool_rot"][r][k]
            write("site_xmat", 3 * r + k, fk["tool_rot"][r][k])
    # The scene, unchanged within the episode.
    ox, oy, radius = read("obstacle_pos", 0), read("obstacle_pos", 1), read("obstacle_radius")
    goals = [(read("goal_pos", 2 * g), read("goal_pos", 2 * g + 1)) for g in range(n_goals)]
    write("obstacle_pos", 0, ox)
    write("obstacle_pos", 1, oy)
    write("obstacle_radius", 0, radius)
    for g, (gx, gy) in enumerate(goals):
        write("goal_pos", 2 * g, gx)
        write("goal_pos", 2 * g + 1, gy)
    # The observation's geometry (BaxterReach._observe).
    px, py = fk["tool_pos"][0], fk["tool_pos"][1]
    yaw = (fk["tool_rot"][0][0], fk["tool_rot"][1][0])
    norm = jnp.sqrt(yaw[0] * yaw[0] + yaw[1] * yaw[1] + 1e-12)
    centre = jnp.sqrt((ox - px) * (ox - px) + (oy - py) * (oy - py) + 1e-12)
    base = [ox, oy, _const(c.table_height)]
    top = [ox, oy, _const(np.float32(c.table_height) + np.float32(c.obstacle_height))]
    clearance = None
    for k, (a, b) in enumerate(fk["capsules"]):
        gap = segment_distance(a, b, base, top) - _const(chain.capsule_radius[k]) - radius
        clearance = gap if clearance is None else jnp.minimum(clearance, gap)
    pos_out[0], pos_out[1] = px, py
    vel_out[0], vel_out[1] = (px - tool[0]) / c.dt, (py - tool[1]) / c.dt
    rot_out[0], rot_out[1] = yaw[0] / norm, yaw[1] / norm
    obstacle_dist_out[0] = centre - radius
    clearance_out[0] = clearance
    for g, (gx, gy) in enumerate(goals):
        goal_dist_out[g] = jnp.sqrt((gx - px) * (gx - px) + (gy - py) * (gy - py) + 1e-12)


def arm_step(env, row: jax.Array, action: jax.Array, *, interpret: bool = False, num_warps: int = 1,
             unit: bool = False) -> StepOut:
    """The arm's part of `BaxterReach.step` for one environment (batch it with `vmap`).

    Args:
      env: the `BaxterReach` (its config and arm, closed over).
      row: the (layout.size,) row the reset or the last step wrote (:func:`pack_row`).
      action: (2,) planar velocity, before the step's clip; with `unit`, `BaxterReach.step_unit`'s
        normalised command (its norm clipped to 1 and scaled by `max_speed` in the kernel).
    """
    from arbjax import fused_update as fu

    chain = _Chain.of(env.arm)
    layout = row_layout(env)
    if row.shape != (layout.size,):
        raise ValueError(f"fused_env: row of shape {row.shape}, expected ({layout.size},)")
    f32 = jnp.float32
    out_shape = StepOut(
        row=jax.ShapeDtypeStruct((layout.size,), f32),
        qpos=jax.ShapeDtypeStruct((layout.joints,), f32), qvel=jax.ShapeDtypeStruct((layout.joints,), f32),
        xpos=jax.ShapeDtypeStruct((layout.bodies, 3), f32), xmat=jax.ShapeDtypeStruct((layout.bodies, 3, 3), f32),
        site_xpos=jax.ShapeDtypeStruct((1, 3), f32), site_xmat=jax.ShapeDtypeStruct((1, 3, 3), f32),
        gripper_pos=jax.ShapeDtypeStruct((2,), f32), gripper_vel=jax.ShapeDtypeStruct((2,), f32),
        rot=jax.ShapeDtypeStruct((2,), f32), goal_dist=jax.ShapeDtypeStruct((layout.goals,), f32),
        obstacle_dist=jax.ShapeDtypeStruct((1,), f32), arm_clearance=jax.ShapeDtypeStruct((1,), f32))
    kernel = lambda *refs: _kernel(env, chain, layout, unit, *refs)  # noqa: E731
    out = pl.pallas_call(kernel, out_shape=tuple(out_shape), interpret=interpret, name="arm_step",
                         **fu.compiler_params(num_warps, interpret))(jnp.asarray(row, f32), jnp.asarray(action, f32))
    return StepOut(*out)
