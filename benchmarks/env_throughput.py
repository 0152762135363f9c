"""Env-steps per second of BaxterReach against batch size, beside plain MJX and MuJoCo C.

Rows:
- `arbjax step`: `BaxterReach.step` (chain FK read off the mjx.Model, 5-D DLS, all capsule
  distances, rewards), vmapped over the batch inside one compiled `lax.scan`.
- `plain MJX step`: the same controller and checks written on `mjx.kinematics` (poses, joint
  axes and anchors, geom frames from MJX), what a user of MJX would write first.
- `MuJoCo C (Python loop)`: `mj_kinematics` + `mj_jacSite` + numpy DLS per env on the CPU.
- `full task step`: the arbitration task's step, env + the shipped sub-policy for all goals +
  intent update + simulated user + s_t (`ArbitrationEnv.step`).

Also the latency of one step for a single env inside a compiled scan. Usage:

    python benchmarks/env_throughput.py [--max-batch 16384] [--steps 50]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from arbjax import env as env_lib
from arbjax.robot import geometry, kinematics

try:
    from benchmarks import _common
except ImportError:  # run as a script from the benchmarks folder
    import _common


def actions(t, batch):
    angle = 0.3 * t + jnp.arange(batch) * 0.01
    return 0.12 * jnp.stack([jnp.cos(angle), jnp.sin(angle)], -1)


def make_arbjax_rollout(env, steps):
    def rollout(states):
        def body(s, t):
            s = jax.vmap(env.step)(s, actions(t, s.reward.shape[0]))
            return s, s.reward
        _, rewards = jax.lax.scan(body, states, jnp.arange(steps, dtype=jnp.float32))
        return rewards.sum()
    return jax.jit(rollout)


def make_task_rollout(env, steps):
    """The arbitration task's step: env + sub-policies for all goals + intent + user (+ s_t)."""
    from arbjax import subpolicy
    from arbjax.task import arbitration

    arb = arbitration.ArbitrationEnv(env, subpolicy.load(None, env.config))

    def rollout(states):
        def body(s, t):
            s = jax.vmap(arb.step)(s, actions(t, s.reward.shape[0]) / env.config.max_speed)
            # Consume s_t (sub-policies, scores, user action), else XLA drops them as dead code.
            return s, s.reward + jnp.sum(s.obs, -1)
        _, rewards = jax.lax.scan(body, states, jnp.arange(steps, dtype=jnp.float32))
        return rewards.sum()
    return arb, jax.jit(rollout)


def make_mjx_step(env):
    """BaxterReach's step with every pose from `mjx.kinematics` (the MJX reference path)."""
    model = env.mjx_model
    cmodel = kinematics.load_model()
    cfg = env.config
    site = cmodel.site("tool").id
    caps = np.array([cmodel.geom(n).id for n in kinematics.CAPSULE_GEOMS])
    half = jnp.asarray(cmodel.geom_size[caps, 1], jnp.float32)
    gains = cfg.gains()

    def poses(data):
        data = mjx.kinematics(model, data)
        axis = data.geom_xmat[caps][:, :, 2] * half[:, None]
        kin = kinematics.Kinematics(
            body_pos=data.xpos[1:], body_rot=data.xmat[1:], joint_axis=data.xaxis,
            joint_pos=data.xanchor, tool_pos=data.site_xpos[site], tool_rot=data.xmat[-1],
            capsule_a=data.geom_xpos[caps] - axis, capsule_b=data.geom_xpos[caps] + axis)
        return data, kin

    def step(carry, action):
        data, scene, home = carry
        data, kin = poses(data)
        dq = kinematics.dls_joint_velocity(env.arm, kin, data.qpos, action, cfg.plane_height, home, gains)
        data = data.replace(qpos=kinematics.integrate(env.arm, data.qpos, dq, cfg.dt))
        data, kin = poses(data)
        base = jnp.concatenate([scene.obstacle_pos, jnp.array([cfg.table_height])])
        top = base + jnp.array([0.0, 0.0, cfg.obstacle_height])
        gap = geometry.segment_segment_distance(kin.capsule_a, kin.capsule_b, base, top)
        collision = jnp.any(gap - env.arm.capsule_radius - scene.obstacle_radius < 0)
        return (data, scene, home), cfg.reward_collision * collision

    def rollout(carry, steps):
        def body(c, t):
            c, r = jax.vmap(step)(c, actions(t, c[0].qpos.shape[0]))
            return c, r
        _, r = jax.lax.scan(body, carry, jnp.arange(steps, dtype=jnp.float32))
        return r.sum()

    return jax.jit(rollout, static_argnums=1)


def mujoco_c_steps_per_second(env, start_qpos, steps):
    """A Python loop over envs and steps with MuJoCo C kinematics and a numpy DLS solve."""
    model = kinematics.load_model()
    cfg = env.config
    qpos = np.array(start_qpos, np.float64)
    batch = qpos.shape[0]
    datas = [mujoco.MjData(model) for _ in range(batch)]
    site = model.site("tool").id
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    lam2 = cfg.dls_damping**2
    start = time.perf_counter()
    for t in range(steps):
        for i, d in enumerate(datas):
            d.qpos[:] = qpos[i]
            mujoco.mj_kinematics(model, d)
            mujoco.mj_comPos(model, d)
            mujoco.mj_jacSite(model, d, jacp, jacr, site)
            jac = np.vstack([jacp, jacr[:2]])
            z = d.site_xmat[site].reshape(3, 3)[:, 2]
            angle = 0.3 * t + i * 0.01
            target = np.array([0.12 * np.cos(angle), 0.12 * np.sin(angle),
                               cfg.height_gain * (cfg.plane_height - d.site_xpos[site, 2]),
                               -cfg.orientation_gain * z[1], cfg.orientation_gain * z[0]])
            dq = jac.T @ np.linalg.solve(jac @ jac.T + lam2 * np.eye(5), target)
            qpos[i] = np.clip(qpos[i] + cfg.dt * dq, model.jnt_range[:, 0], model.jnt_range[:, 1])
            mujoco.mj_kinematics(model, d)
            for g in range(model.ngeom):  # the capsule checks a user would loop over
                _ = d.geom_xpos[g]
    return batch * steps / (time.perf_counter() - start)


def single_env_latency(fn, arg, steps):
    seconds = _common.time_fn(fn, arg, repeats=5, warmup=1)
    return seconds / steps * 1e6


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-batch", type=int, default=16384)
    parser.add_argument("--max-mjx-batch", type=int, default=16,
                        help="plain MJX is slow on the CPU; cap its batch separately")
    parser.add_argument("--max-c-batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--no-append", action="store_true", help="print only, record nothing (benchmarks/results, README.md)")
    args = parser.parse_args(argv)

    env = env_lib.BaxterReach()
    batches = [b for b in (1, 16, 256, 1024, 4096, 16384, 65536, 131072) if b <= args.max_batch]
    ours = make_arbjax_rollout(env, args.steps)
    plain = make_mjx_step(env)
    arb, task = make_task_rollout(env, args.steps)
    rows = []
    for batch in batches:
        states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(batch), batch))
        t_ours = _common.time_fn(ours, states, repeats=3, warmup=1)
        rate_ours = batch * args.steps / t_ours
        task_states = jax.jit(jax.vmap(arb.reset))(jax.random.split(jax.random.PRNGKey(batch), batch))
        rate_task = batch * args.steps / _common.time_fn(task, task_states, repeats=3, warmup=1)
        rate_mjx = rate_c = float("nan")
        if batch <= args.max_mjx_batch:
            carry = (states.data, states.info["scene"], states.info["home_qpos"])
            t_mjx = _common.time_fn(plain, carry, args.steps, repeats=3, warmup=1)
            rate_mjx = batch * args.steps / t_mjx
        if batch <= args.max_c_batch:
            rate_c = mujoco_c_steps_per_second(env, states.data.qpos, max(5, args.steps // 5))
        fmt = lambda r: "-" if np.isnan(r) else _common.format_rate(r)  # noqa: E731
        ratio = "-" if np.isnan(rate_mjx) else f"{rate_ours / rate_mjx:.1f}x"
        rows.append([batch, fmt(rate_ours), fmt(rate_task), fmt(rate_mjx), fmt(rate_c), ratio])
        print(rows[-1], flush=True)

    # Single-env latency inside a compiled scan (the sequential DDPG loop runs at this speed).
    steps = 200
    single = jax.jit(lambda s: jax.lax.scan(lambda s, t: (env.step(s, actions(t, 1)[0]), None), s,
                                            jnp.arange(steps, dtype=jnp.float32))[0].reward)
    lat_ours = single_env_latency(single, env.reset(jax.random.PRNGKey(0)), steps)
    single_task = jax.jit(lambda s: jax.lax.scan(
        lambda s, t: (arb.step(s, actions(t, 1)[0] / env.config.max_speed), None), s,
        jnp.arange(steps, dtype=jnp.float32))[0].obs)
    lat_task = single_env_latency(single_task, arb.reset(jax.random.PRNGKey(0)), steps)
    s0 = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 1))
    lat_mjx = _common.time_fn(plain, (s0.data, s0.info["scene"], s0.info["home_qpos"]), steps,
                              repeats=5, warmup=1) / steps * 1e6

    table = _common.markdown_table(
        ["batch", "arbjax step (env-steps/s)", "full task step", "plain MJX step", "MuJoCo C, Python loop",
         "arbjax / MJX"], rows)
    latency = _common.markdown_table(
        ["single env in a compiled scan", "us per step"],
        [["arbjax step", f"{lat_ours:.1f}"], ["full task step (env + sub-policies + intent + user)",
                                                f"{lat_task:.1f}"], ["plain MJX step", f"{lat_mjx:.1f}"]])
    print(table)
    print(latency)
    if not args.no_append:
        path = _common.append_results(
            "Environment throughput (benchmarks/env_throughput.py)", _common.command_line(),
            table + "\n\n" + latency,
            notes=f"{args.steps} steps per timed rollout; MuJoCo C row: a Python loop over envs "
                  "(mj_kinematics + mj_jacSite + numpy solve), the baseline a user would otherwise write.")
        print(f"appended to {path}")


if __name__ == "__main__":
    main()
