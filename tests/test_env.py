"""Tests of the Baxter model, its kinematics, the DLS controller, collisions and BaxterReach."""

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from scipy.spatial.distance import cdist

from arbjax import env as env_lib
from arbjax.robot import geometry, kinematics

# Joint limits of baxter_description (shared/facts/baxter-kinematics.md).
FACT_LIMITS = {
    "s0": (-1.70168, 1.70168),
    "s1": (-2.147, 1.047),
    "e0": (-3.05418, 3.05418),
    "e1": (-0.05, 2.618),
    "w0": (-3.059, 3.059),
    "w1": (-1.5708, 2.094),
    "w2": (-3.059, 3.059),
}


@pytest.fixture(scope="module")
def params():
    return kinematics.ArmParams.from_model()


@pytest.fixture(scope="module")
def mjx_kinematics():
    """MJX's own forward kinematics of the arm at `qpos`, compiled once for the tests below."""
    mx = kinematics.load_mjx_model()
    return jax.jit(lambda q: mjx.kinematics(mx, mjx.make_data(mx).replace(qpos=q)))


def random_qpos(rng, n, params):
    jr = np.asarray(params.joint_range)
    return rng.uniform(jr[:, 0], jr[:, 1], size=(n, 7)).astype(np.float32)


def test_joint_limits_are_the_published_ones():
    model = kinematics.load_model()
    for name, (lo, hi) in FACT_LIMITS.items():
        np.testing.assert_allclose(model.joint(name).range, (lo, hi), atol=1e-9)


def test_chain_has_baxter_dh_lengths(params):
    """Common-normal lengths between consecutive joint axes: 0.069, 0, 0.069, 0, 0.010, 0."""
    kin = kinematics.forward_kinematics(params, jnp.zeros(7))
    axes, origins = np.asarray(kin.joint_axis, np.float64), np.asarray(kin.joint_pos, np.float64)
    lengths = []
    for i in range(6):
        n = np.cross(axes[i], axes[i + 1])
        assert np.linalg.norm(n) > 0.99  # consecutive axes are perpendicular
        lengths.append(abs(np.dot(origins[i + 1] - origins[i], n / np.linalg.norm(n))))
    np.testing.assert_allclose(lengths, [0.069, 0.0, 0.069, 0.0, 0.010, 0.0], atol=1e-6)


@pytest.mark.slow
def test_fk_matches_mujoco_c_and_mjx(params, mjx_kinematics):
    model = kinematics.load_model()
    data = mujoco.MjData(model)
    mjx_kin = mjx_kinematics
    fk = jax.jit(kinematics.forward_kinematics)
    rng = np.random.default_rng(0)
    body_ids = [model.body(n).id for n in kinematics.CHAIN_BODIES]
    tool = model.site("tool").id
    for q in random_qpos(rng, 20, params):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        kin = fk(params, jnp.asarray(q))
        np.testing.assert_allclose(kin.body_pos, data.xpos[body_ids], atol=1e-5)
        np.testing.assert_allclose(kin.body_rot, data.xmat[body_ids].reshape(-1, 3, 3), atol=1e-5)
        np.testing.assert_allclose(kin.tool_pos, data.site_xpos[tool], atol=1e-5)
        # Capsule endpoints against MuJoCo's geom poses (centre +- half-length along z).
        for c, name in enumerate(kinematics.CAPSULE_GEOMS):
            g = model.geom(name).id
            axis = data.geom_xmat[g].reshape(3, 3)[:, 2] * model.geom_size[g, 1]
            np.testing.assert_allclose(kin.capsule_a[c], data.geom_xpos[g] - axis, atol=1e-5)
            np.testing.assert_allclose(kin.capsule_b[c], data.geom_xpos[g] + axis, atol=1e-5)
        d = mjx_kin(jnp.asarray(q))
        np.testing.assert_allclose(kin.body_pos, np.asarray(d.xpos)[body_ids], atol=1e-5)
        np.testing.assert_allclose(kin.tool_pos, np.asarray(d.site_xpos)[tool], atol=1e-5)


@pytest.mark.slow
def test_env_data_matches_mjx_kinematics(env, mjx_kinematics):
    state = jax.jit(env.reset)(jax.random.PRNGKey(3))
    state = jax.jit(env.step)(state, jnp.array([0.1, 0.05]))
    assert env.mjx_model is kinematics.load_mjx_model()  # the model mjx_kinematics runs
    ref = mjx_kinematics(state.data.qpos)
    np.testing.assert_allclose(state.data.xpos, ref.xpos, atol=1e-5)
    np.testing.assert_allclose(state.data.xmat, ref.xmat, atol=1e-5)
    np.testing.assert_allclose(state.data.site_xpos, ref.site_xpos, atol=1e-5)


@pytest.mark.slow
def test_step_reads_the_chain_poses_back_from_the_data(env, params):
    # BaxterReach.step rebuilds the start pose's kinematics from the MJX data the last step
    # wrote (kinematics.from_poses) instead of running the chain again: the same joint axes,
    # origins and Jacobian as forward_kinematics, and the same step as one that runs it.
    rng = np.random.default_rng(5)
    fk = jax.jit(kinematics.forward_kinematics)
    for q in random_qpos(rng, 5, params):
        kin = fk(params, jnp.asarray(q))
        back = kinematics.from_poses(params, kin.body_pos, kin.body_rot, kin.tool_pos, kin.tool_rot)
        for name in ("joint_axis", "joint_pos", "tool_pos", "tool_rot"):
            np.testing.assert_array_equal(getattr(back, name), getattr(kin, name), err_msg=name)
        np.testing.assert_array_equal(kinematics.task_jacobian(back), kinematics.task_jacobian(kin))
    state = jax.jit(env.reset)(jax.random.PRNGKey(4))
    for action in (jnp.array([0.1, 0.05]), jnp.array([-0.2, 0.1])):
        nxt = jax.jit(env.step)(state, action)
        # The reference: the DLS step from the chain run at the state's qpos.
        kin = fk(params, state.data.qpos)
        c = env.config
        dq = kinematics.dls_joint_velocity(params, kin, state.data.qpos, action * jnp.minimum(
            1.0, c.max_speed / jnp.sqrt(jnp.sum(action * action) + 1e-12)), jnp.float32(c.plane_height),
            state.info["home_qpos"], c.gains())
        np.testing.assert_allclose(nxt.data.qpos, kinematics.integrate(params, state.data.qpos, dq, c.dt),
                                   atol=1e-6)
        state = nxt


def test_ik_reaches_the_whole_workspace_pointing_down(params):
    # The one workspace of every shipped scene, which EnvConfig.validate therefore does not check.
    assert {env_lib.workspace_geometry(s) for s in env_lib.SCENES.values()} == {
        env_lib.workspace_geometry(env_lib.default_config())}
    cfg = env_lib.default_config()
    (x0, y0), (x1, y1) = cfg.workspace_bounds()
    xy = np.stack(np.meshgrid(np.linspace(x0, x1, 9), np.linspace(y0, y1, 9)), -1).reshape(-1, 2)
    seed = jnp.asarray(env_lib.UNTUCKED_QPOS)
    q, res = jax.jit(jax.vmap(lambda p: kinematics.solve_ik(
        params, p, cfg.plane_height, seed, kinematics.DLSGains(), cfg.ik_iterations)))(jnp.asarray(xy, jnp.float32))
    assert np.abs(np.asarray(res[:, :3])).max() < 1e-3  # within 1 mm
    assert np.abs(np.asarray(res[:, 3:])).max() < 1e-3  # tool axis within 1 mrad of straight down
    jr = np.asarray(params.joint_range)
    assert np.all(np.asarray(q) >= jr[:, 0]) and np.all(np.asarray(q) <= jr[:, 1])


def test_ik_in_one_loop_is_the_two_halves_bit_for_bit(params):
    """`solve_ik` runs its two halves (posture pull and damping 0.05, then neither) as one loop
    that picks each iteration's constants; a reference with a loop per half, as the method
    reads, gives the same bits."""
    cfg, gains = env_lib.default_config(), kinematics.DLSGains()
    (x0, y0), (x1, y1) = cfg.workspace_bounds()
    xy = jnp.asarray(np.random.default_rng(0).uniform((x0, y0), (x1, y1), (64, 2)), jnp.float32)
    seed = jnp.asarray(env_lib.UNTUCKED_QPOS, jnp.float32)
    height, n = jnp.float32(cfg.plane_height), cfg.ik_iterations

    def two_loops(target_xy):
        target = jnp.concatenate([target_xy, jnp.reshape(height, (1,))])

        def newton(q, posture, damping):
            kin = kinematics.forward_kinematics(params, q)
            err = jnp.concatenate([target - kin.tool_pos, kinematics.pointing_error(kin.tool_rot)])
            jac = kinematics.task_jacobian(kin)
            gram = jac @ jac.T + damping**2 * jnp.eye(5, dtype=jac.dtype)
            pull = posture * (seed - q)
            dq = pull + jac.T @ kinematics.spd_solve(gram, err - jac @ pull)
            return jnp.clip(q + 0.5 * dq, params.joint_range[:, 0], params.joint_range[:, 1])

        q = jax.lax.fori_loop(0, n // 2, lambda _, q: newton(q, 0.1, gains.damping), seed)
        return jax.lax.fori_loop(0, n - n // 2, lambda _, q: newton(q, 0.0, 1e-3), q)

    want = jax.jit(jax.vmap(two_loops))(xy)
    got = jax.jit(jax.vmap(lambda p: kinematics.solve_ik(params, p, height, seed, gains, n)[0]))(xy)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_dls_step_moves_in_commanded_direction(env):
    cfg = env.config
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    rng = np.random.default_rng(1)
    for i in range(10):
        state = reset(jax.random.PRNGKey(i))
        angle = rng.uniform(-np.pi, np.pi)
        cmd = cfg.max_speed * np.array([np.cos(angle), np.sin(angle)], np.float32)
        for _ in range(3):
            nxt = step(state, cmd)
            moved = np.asarray(nxt.obs.gripper_pos - state.obs.gripper_pos)
            cos = moved @ cmd / (np.linalg.norm(moved) * np.linalg.norm(cmd))
            assert cos > 0.99, (i, cos)
            # Speed within 10% of the command; height within 2 mm; tool axis within 1 degree.
            assert abs(np.linalg.norm(moved) / cfg.dt - cfg.max_speed) < 0.1 * cfg.max_speed
            assert abs(float(nxt.data.site_xpos[0, 2]) - cfg.plane_height) < 2e-3
            assert float(-nxt.data.site_xmat[0, 2, 2]) > np.cos(np.deg2rad(1.0))
            state = nxt


def test_segment_distance_against_brute_force():
    rng = np.random.default_rng(2)
    p1, q1, p2, q2 = (rng.normal(size=(200, 3)) for _ in range(4))
    q2[:10] = p2[:10]  # degenerate second segments
    q1[10:20] = p1[10:20] + 1e-3 * rng.normal(size=(10, 3))
    d = np.asarray(geometry.segment_segment_distance(*(jnp.asarray(a, jnp.float32) for a in (p1, q1, p2, q2))))
    t = np.linspace(0, 1, 401)
    a = p1[:, None] + (q1 - p1)[:, None] * t[None, :, None]
    b = p2[:, None] + (q2 - p2)[:, None] * t[None, :, None]
    brute = np.array([cdist(x, y).min() for x, y in zip(a, b)])  # all 401 x 401 point pairs
    np.testing.assert_allclose(d, brute, atol=5e-3)
    assert np.all(d <= brute + 1e-5)  # the closed form is never above a sampled distance


def _brute_clearance(kin, scene, env):
    """Dense points on every capsule axis against the obstacle axis segment."""
    cfg = env.config
    t = np.linspace(0, 1, 600)[:, None]
    a, b = np.asarray(kin.capsule_a, np.float64), np.asarray(kin.capsule_b, np.float64)
    base = np.array([*np.asarray(scene.obstacle_pos), cfg.table_height])
    top = base + np.array([0, 0, cfg.obstacle_height])
    axis_pts = base + (top - base) * np.linspace(0, 1, 600)[:, None]
    out = []
    for c in range(a.shape[0]):
        pts = a[c] + (b[c] - a[c]) * t
        d = cdist(pts, axis_pts).min()
        out.append(d - float(env.arm.capsule_radius[c]) - float(scene.obstacle_radius))
    return np.array(out)


@pytest.mark.slow
def test_collision_check_matches_brute_force(params):
    # The tall scene's 50 cm obstacle, which random configurations of the arm do hit (the check
    # does not depend on the height; over the 12 cm one hardly any random pose collides).
    env = env_lib.BaxterReach(env_lib.scene_config("tall"))
    rng = np.random.default_rng(3)
    clearance = jax.jit(lambda q, s: env.capsule_clearance(kinematics.forward_kinematics(params, q), s))
    scenes = jax.jit(jax.vmap(env.sample_scene))(jax.random.split(jax.random.PRNGKey(0), 30))
    qs = random_qpos(rng, 30, params)
    hits = 0
    for i in range(30):
        scene = jax.tree_util.tree_map(lambda x, i=i: x[i], scenes)
        got = np.asarray(clearance(jnp.asarray(qs[i]), scene))
        kin = kinematics.forward_kinematics(params, jnp.asarray(qs[i]))
        want = _brute_clearance(kin, scene, env)
        np.testing.assert_allclose(got, want, atol=3e-3)
        # Collision verdicts agree wherever the sampled distance is not within its 3 mm error.
        clear = np.abs(want) > 3e-3
        np.testing.assert_array_equal((got < 0)[clear], (want < 0)[clear])
        hits += int(np.any(want < 0))
    assert hits > 0  # some random configurations do collide


@pytest.mark.slow
def test_only_the_elbow_touches(params):
    """A configuration where the gripper is clear but the elbow capsule hits a tall pillar."""
    env = env_lib.BaxterReach(env_lib.default_config().replace(obstacle_height=0.9))
    seed = jnp.asarray(env_lib.UNTUCKED_QPOS)
    q, _ = kinematics.solve_ik(params, jnp.array([0.45, -0.25]), -0.30, seed, kinematics.DLSGains(), 40)
    kin = kinematics.forward_kinematics(params, q)
    # The elbow (lower_elbow capsule, e1 to w0) hangs at y ~ -0.41..-0.47, 30-38 cm above the
    # plane, while the gripper is at y = -0.25: a pillar 4 cm beyond the elbow, away from the
    # gripper, overlaps the 6 cm elbow capsule and is ~25 cm from the gripper.
    elbow = kinematics.CAPSULE_GEOMS.index("lower_elbow")
    centre = 0.5 * (np.asarray(kin.capsule_a[elbow]) + np.asarray(kin.capsule_b[elbow]))
    scene = env_lib.Scene(
        goal_pos=jnp.zeros((3, 2)), obstacle_pos=jnp.asarray(centre[:2]) + jnp.array([0.0, -0.04]),
        obstacle_radius=jnp.float32(0.035), start_pos=jnp.zeros(2))
    gap = np.asarray(env.capsule_clearance(kin, scene))
    brute = _brute_clearance(kin, scene, env)
    np.testing.assert_allclose(gap, brute, atol=3e-3)
    assert gap[elbow] < 0 and brute[elbow] < 0
    for name in ("gripper", "wrist", "lower_forearm"):
        c = kinematics.CAPSULE_GEOMS.index(name)
        assert gap[c] > 0.1 and brute[c] > 0.1
    # And the environment reports it as a collision.
    obs = env._observe(kin, jnp.zeros(2), scene)
    assert float(env._events(obs, jnp.int32(0))["collision"]) == 1.0


@pytest.mark.slow
def test_vmap_shapes_finite_and_no_retrace(env):
    keys = jax.random.split(jax.random.PRNGKey(0), 16)
    reset = jax.jit(jax.vmap(env.reset))

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(s, a):
        return jax.vmap(env.step)(s, a)

    state = reset(keys)
    chex.assert_shape(state.obs.gripper_pos, (16, 2))
    chex.assert_shape(state.obs.goal_pos, (16, 3, 2))
    chex.assert_shape(state.data.qpos, (16, 7))
    for t in range(4):
        state = step(state, jnp.full((16, 2), 0.1 * (-1) ** t))
    chex.assert_shape(jax.vmap(lambda o: o.vector())(state.obs), (16, env.observation_size))
    chex.assert_tree_all_finite(state)


@pytest.mark.slow
def test_reset_samples_inside_ranges(env):
    cfg = env.config
    scenes = jax.jit(jax.vmap(env.sample_scene))(jax.random.split(jax.random.PRNGKey(1), 500))
    gp = np.asarray(scenes.goal_pos)
    assert gp[..., 0].min() >= cfg.goal_x_range[0] and gp[..., 0].max() <= cfg.goal_x_range[1]
    assert gp[..., 1].min() >= cfg.goal_y_span[0] and gp[..., 1].max() <= cfg.goal_y_span[1]
    assert np.all(np.diff(gp[..., 1], axis=-1) > 0)  # goals ordered along y
    op = np.asarray(scenes.obstacle_pos)
    assert cfg.obstacle_x_range[0] <= op[:, 0].min() and op[:, 0].max() <= cfg.obstacle_x_range[1]
    assert cfg.obstacle_y_range[0] <= op[:, 1].min() and op[:, 1].max() <= cfg.obstacle_y_range[1]
    r = np.asarray(scenes.obstacle_radius)
    assert cfg.obstacle_radius_range[0] <= r.min() and r.max() <= cfg.obstacle_radius_range[1]
    sp = np.asarray(scenes.start_pos)
    assert cfg.start_x_range[0] <= sp[:, 0].min() and sp[:, 0].max() <= cfg.start_x_range[1]
    # The gripper starts behind the obstacle (closer to the robot).
    assert np.all(sp[:, 0] < op[:, 0])
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(2), 50))
    np.testing.assert_allclose(states.obs.gripper_pos, states.info["scene"].start_pos, atol=1e-3)
    goals = np.asarray(states.info["true_goal"])
    assert set(goals.tolist()) == {0, 1, 2}


def test_rewards_and_termination(env):
    """Drive straight at the true goal: reaches it (+10, terminated) unless blocked."""
    cfg = env.config
    state = jax.jit(env.reset)(jax.random.PRNGKey(4))
    step = jax.jit(env.step)
    goal = state.info["scene"].goal_pos[state.info["true_goal"]]
    total = 0.0
    for _ in range(cfg.episode_length):
        d = goal - state.obs.gripper_pos
        state = step(state, cfg.max_speed * d / jnp.linalg.norm(d))
        m = state.metrics
        assert float(state.reward) == pytest.approx(
            -10 * float(m["collision"]) - 2 * float(m["boundary"]) + 10 * float(m["goal_reached"]))
        total += float(state.reward)
        if float(state.done):
            break
    assert float(state.info["terminated"]) == 1.0 and float(state.info["truncated"]) == 0.0
    assert float(state.metrics["goal_reached"]) == 1.0


def test_boundary_and_truncation(env):
    cfg = env.config.replace(episode_length=30)
    small = env_lib.BaxterReach(cfg)
    state = jax.jit(small.reset)(jax.random.PRNGKey(5))
    step = jax.jit(small.step)
    for _ in range(30):
        state = step(state, jnp.array([-cfg.max_speed, 0.0]))  # back toward the robot, out of bounds
    assert float(state.metrics["boundary"]) == 1.0
    assert float(state.metrics["reward_boundary"]) == -2.0
    assert float(state.info["truncated"]) == 1.0 and float(state.info["terminated"]) == 0.0


def test_nonfinite_actions_hold_still(env):
    state = jax.jit(env.reset)(jax.random.PRNGKey(6))
    step = jax.jit(env.step)
    nxt = step(state, jnp.array([jnp.nan, jnp.inf]))
    chex.assert_tree_all_finite(nxt)
    assert float(nxt.metrics["nonfinite_action"]) == 1.0
    np.testing.assert_allclose(nxt.obs.gripper_pos, state.obs.gripper_pos, atol=2e-3)
    half = step(state, jnp.array([0.1, jnp.nan]))
    assert float(half.obs.gripper_pos[0] - state.obs.gripper_pos[0]) > 0.005


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("episode_length", -5, "episode_length=-5"),
        ("workspace_size", -0.5, "workspace_size=-0.5"),
        ("max_speed", float("nan"), "max_speed=nan"),
        ("obstacle_radius_range", (0.05, 0.01), "obstacle_radius_range"),
        ("workspace_center", (1.5, -0.35), "cannot reach"),
    ],
)
def test_bad_config_is_rejected_before_compiling(field, value, match):
    cfg = env_lib.default_config()
    if field == "workspace_center":
        # Move every placement range with the workspace so only reachability is wrong.
        dx = value[0] - cfg.workspace_center[0]
        cfg = cfg.replace(
            goal_x_range=tuple(v + dx for v in cfg.goal_x_range),
            obstacle_x_range=tuple(v + dx for v in cfg.obstacle_x_range),
            start_x_range=tuple(v + dx for v in cfg.start_x_range))
    with pytest.raises(ValueError, match=match.replace("(", r"\(")):
        env_lib.BaxterReach(cfg.replace(**{field: value}))
