"""The env step's arm as one Pallas kernel (`arbjax.fused_env`, `EnvConfig.fused_step`):
the same step as XLA's ops, in Pallas' interpreter, and one Triton kernel when lowered for CUDA."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arbjax import env as env_lib
from arbjax import fused_env, kinematics

BATCH = 32  # every test steps this many environments: the interpreted kernel compiles once (~30 s)


@pytest.fixture(scope="module")
def envs():
    """(XLA's env, the kernel's env, their jitted batched steps)."""
    xla = env_lib.make()
    kernel = env_lib.make(env_lib.default_config().replace(fused_step="interpret"))
    return xla, kernel, jax.jit(jax.vmap(xla.step)), jax.jit(jax.vmap(kernel.step))


@pytest.fixture(scope="module")
def unit_steps(envs):
    """XLA's and the kernel's jitted batched `step_unit` (the normalised command ArbitrationEnv passes)."""
    xla, kernel, _, _ = envs
    return jax.jit(jax.vmap(xla.step_unit)), jax.jit(jax.vmap(kernel.step_unit))


def _states(env, key, n):
    """n states at random joint angles (some joints exactly at a limit), home postures, scenes
    and goals, their poses the chain's own (as a reset or a step writes them)."""
    k_q, k_home, k_edge, k_side, k_reset = jax.random.split(key, 5)
    lo, hi = np.asarray(env.arm.joint_range).T
    q = jax.random.uniform(k_q, (n, 7), minval=lo, maxval=hi)
    edge = jax.random.bernoulli(k_edge, 0.15, (n, 7))
    q = jnp.where(edge, jnp.where(jax.random.bernoulli(k_side, 0.5, (n, 7)), hi, lo), q)
    home = jax.random.uniform(k_home, (n, 7), minval=lo, maxval=hi)

    def one(key, q, home):
        state = env.reset(key)
        data = env._sync_data(state.data, q, jnp.zeros(7), kinematics.forward_kinematics(env.arm, q))
        info = {**state.info, "home_qpos": home}
        info["arm"] = fused_env.pack_row(env, data, home, info["scene"])
        return state.replace(data=data, info=info)

    return jax.jit(jax.vmap(one))(jax.random.split(k_reset, n), q, home)


def _actions(key, n):
    a = jax.random.normal(key, (n, 2)) * 0.2  # many beyond max_speed (clipped)
    a = a.at[0].set(jnp.array([jnp.nan, 0.1])).at[1].set(jnp.array([jnp.inf, -jnp.inf])).at[2].set(0.0)
    return a


def _close(got, want, what):
    tol = {"qvel": 3e-4, "gripper_vel": 3e-5}  # DLS rounding (a 5x5 solve); velocities are / dt
    for path, a in jax.tree_util.tree_leaves_with_path(want):
        name = jax.tree_util.keystr(path)
        b = dict((jax.tree_util.keystr(p), x) for p, x in jax.tree_util.tree_leaves_with_path(got))[name]
        if np.issubdtype(np.asarray(a).dtype, np.floating):
            atol = next((t for k, t in tol.items() if k in name), 1e-5)
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=atol, rtol=0, err_msg=f"{what} {name}")
        else:
            np.testing.assert_array_equal(np.asarray(b), np.asarray(a), err_msg=f"{what} {name}")


def test_kernel_step_equals_xla_step(envs):
    xla, kernel, xla_step, kernel_step = envs
    states = _states(xla, jax.random.PRNGKey(0), BATCH)
    actions = _actions(jax.random.PRNGKey(1), BATCH)
    want, got = xla_step(states, actions), kernel_step(states, actions)
    _close(got, want, "one step")
    # The row the kernel wrote is the one the next step reads: the new data's poses (the same
    # values; in the interpreter XLA may compute the two copies in fusions that round apart).
    row = jax.vmap(lambda s: fused_env.pack_row(kernel, s.data, s.info["home_qpos"], s.info["scene"]))(got)
    np.testing.assert_allclose(got.info["arm"], row, atol=1e-6, rtol=0)
    # The limits did something here: some joints at a limit did not move further into it.
    lo, hi = np.asarray(xla.arm.joint_range).T
    q, dq = np.asarray(states.data.qpos), np.asarray(got.data.qvel)
    assert np.any(q <= lo + 0.02) and np.all(dq[q <= lo + 0.02] >= 0) and np.all(dq[q >= hi - 0.02] <= 0)
    assert float(got.metrics["nonfinite_action"][0]) == 1.0 and float(got.metrics["nonfinite_action"][3]) == 0.0


def test_unit_command_is_clipped_and_scaled_as_the_arbitration_env_did(envs, unit_steps):
    """`step_unit(s, a)` is `step(s, max_speed * clip_norm(a with non-finite entries 0, 1))`, with
    XLA's ops (up to the rounding of XLA's fusions: the command's clip is in the step's program
    here) and in the kernel, which clips and scales the command itself."""
    from arbjax import users

    xla, _, xla_step, _ = envs
    xla_unit, kernel_unit = unit_steps
    states = _states(xla, jax.random.PRNGKey(5), BATCH)
    commands = _actions(jax.random.PRNGKey(6), BATCH) * 8.0  # many of norm > 1; NaN and inf entries
    assert np.sum(np.linalg.norm(np.nan_to_num(commands, posinf=0, neginf=0), axis=-1) > 1) > BATCH // 2
    velocity = xla.config.max_speed * users.clip_norm(jnp.where(jnp.isfinite(commands), commands, 0.0), 1.0)
    want = xla_step(states, velocity)
    _close(xla_unit(states, commands), want, "one unit step, XLA's ops")
    got = kernel_unit(states, commands)
    _close(got, want, "one unit step")
    # The command's non-finite entries were zeroed before the step, as in ArbitrationEnv: none counted.
    assert not np.any(got.metrics["nonfinite_action"]) and not np.any(want.metrics["nonfinite_action"])


def test_kernel_dls_is_as_close_to_float64_as_xla(envs):
    """An independent reference: the DLS step in float64 numpy from the same poses."""
    xla, _, xla_step, kernel_step = envs
    states = _states(xla, jax.random.PRNGKey(2), BATCH)
    actions = jax.random.normal(jax.random.PRNGKey(3), (BATCH, 2)) * 0.1
    g, c = xla.config.gains(), xla.config
    rng = np.asarray(xla.arm.joint_range, np.float64)
    joints = [i + 1 for i, j in enumerate(xla.arm.body_joint) if j >= 0]

    def reference(i):
        xm, xp = np.asarray(states.data.xmat[i], np.float64), np.asarray(states.data.xpos[i], np.float64)
        q, home = np.asarray(states.data.qpos[i], np.float64), np.asarray(states.info["home_qpos"][i], np.float64)
        tool, rot = np.asarray(states.data.site_xpos[i, 0], np.float64), np.asarray(states.data.site_xmat[i, 0], np.float64)
        axes, origins = xm[joints, :, 2], xp[joints]
        jac = np.concatenate([np.cross(axes, tool - origins).T, axes[:, :2].T])
        v = np.asarray(actions[i], np.float64)
        v = v * min(1.0, c.max_speed / np.sqrt(v @ v + 1e-12))
        target = np.concatenate([v, [g.height_gain * (c.plane_height - tool[2])],
                                 g.orientation_gain * np.array([-rot[1, 2], rot[0, 2]])])
        posture = g.posture_gain * (home - q)
        dq = posture + jac.T @ np.linalg.solve(jac @ jac.T + g.damping**2 * np.eye(5), target - jac @ posture)
        lo, hi = rng[:, 0] + g.limit_margin, rng[:, 1] - g.limit_margin
        dq = np.where((q <= lo) & (dq < 0) | (q >= hi) & (dq > 0), 0.0, dq)
        return dq * min(1.0, g.max_joint_speed / max(np.abs(dq).max(), 1e-9))

    want = np.stack([reference(i) for i in range(BATCH)])
    err_kernel = np.abs(np.asarray(kernel_step(states, actions).data.qvel) - want).max()
    err_xla = np.abs(np.asarray(xla_step(states, actions).data.qvel) - want).max()
    assert err_kernel < 1e-4 and err_kernel <= 2 * err_xla + 1e-6, (err_kernel, err_xla)


def test_episode_with_the_kernel_follows_xla(envs, unit_steps):
    """20-step rollouts, with the normalised commands the arbitration env passes (`step_unit`):
    the same events, poses within float32 drift."""
    xla, _, _, _ = envs
    xla_step, kernel_step = unit_steps
    states = [_states(xla, jax.random.PRNGKey(4), BATCH)] * 2
    for t in range(20):
        a = [1.2 * jnp.stack([jnp.cos(0.2 * t + 3 * s.obs.gripper_pos[:, 1]), jnp.sin(0.1 * t + s.obs.rot[:, 0])], -1)
             for s in states]
        states = [xla_step(states[0], a[0]), kernel_step(states[1], a[1])]
        np.testing.assert_allclose(states[1].data.qpos, states[0].data.qpos, atol=2e-4, err_msg=f"step {t}")
        np.testing.assert_allclose(states[1].obs.gripper_pos, states[0].obs.gripper_pos, atol=5e-5)
        for event in ("collision", "boundary", "goal_reached"):
            np.testing.assert_array_equal(states[1].metrics[event], states[0].metrics[event])


def test_fused_step_lowers_to_one_triton_kernel_on_cuda():
    env = env_lib.make(env_lib.default_config().replace(fused_step="on"))
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    text = step.trace(state, jnp.zeros(2)).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count("xla.gpu.triton") == 1 and "arm_step" in text
    # Elsewhere XLA's ops, and the row the kernel would read is kept up to date.
    assert "triton" not in step.trace(state, jnp.zeros(2)).lower(lowering_platforms=("cpu",)).as_text()
    nxt = step(state, jnp.full(2, 0.1))
    chex.assert_trees_all_equal(nxt.info["arm"], fused_env.pack_row(env, nxt.data, nxt.info["home_qpos"],
                                                                     nxt.info["scene"]))


def test_bad_fused_step_is_named():
    with pytest.raises(ValueError, match="fused_step='fast'"):
        env_lib.default_config().replace(fused_step="fast").validate()
    env = env_lib.make()
    with pytest.raises(ValueError, match=r"row of shape \(3,\)"):
        fused_env.arm_step(env, jnp.zeros(3), jnp.zeros(2), interpret=True)
