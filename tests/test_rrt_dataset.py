"""Tests of arbjax.rrt_dataset: the task-plane RRT, the LM trajectory optimiser, the env replay
and the dataset file format."""

import dataclasses
import io
import json
import os
import zipfile

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arbjax import env as env_lib
from arbjax.robot import kinematics
from arbjax.rrt_dataset import dataset as ds
from arbjax.rrt_dataset import files, optimise, rrt
from arbjax.rrt_dataset.config import DatasetConfig

pytestmark = pytest.mark.slow  # whole training runs, planning or servers: `-m "not slow"` skips them

# Smaller than the defaults so that the whole file runs in a few minutes on 2 CPU cores.
# Without DART's noise, so that the stored actions replay open loop (test below); the noise has
# its own test.
CONFIG = DatasetConfig(batch_size=8, tree_size=128, rrt_iterations=192, gn_iterations=15, replay_noise=0.0)


@pytest.fixture(scope="module")
def scene():
    """The obstacle right between the start and the middle goal: the straight line collides."""
    return env_lib.Scene(
        goal_pos=jnp.array([[0.65, -0.53], [0.65, -0.35], [0.65, -0.17]], jnp.float32),
        obstacle_pos=jnp.array([0.455, -0.35], jnp.float32),
        obstacle_radius=jnp.float32(0.04),
        start_pos=jnp.array([0.25, -0.35], jnp.float32),
    )


@pytest.fixture(scope="module")
def planned(env, scene):
    """RRT + optimiser on `scene` toward the middle goal, one compiled call."""
    goal = jnp.int32(1)

    @jax.jit
    def run(key):
        state = env.reset_to(scene, goal)
        q0, xy0 = state.data.qpos, state.obs.gripper_pos
        plan = rrt.plan(env, scene, q0, xy0, goal, key, CONFIG)
        init = optimise.initial_trajectory(env, CONFIG, q0, rrt.resample(plan.path_xy, CONFIG.waypoints))
        problem = optimise.Problem(scene=scene, goal_index=goal, start_xy=xy0,
                                   goal_xy=scene.goal_pos[goal], home_qpos=q0)
        return state, plan, init, problem, optimise.gauss_newton(env, CONFIG, problem, init)

    return jax.device_get(run(jax.random.PRNGKey(0)))


@pytest.fixture(scope="module")
def dataset(env):
    return ds.generate(env, jax.random.PRNGKey(7), 6, CONFIG, seed=7)


def dense_clearance(env, scene, qpos, per_segment=8):
    """Env clearance of every capsule at the waypoints and at joint-space points between them."""
    s = jnp.linspace(0.0, 1.0, per_segment, endpoint=False)
    q = (qpos[:-1, None] + s[None, :, None] * (qpos[1:, None] - qpos[:-1, None])).reshape(-1, 7)
    q = jnp.concatenate([q, qpos[-1:]])
    fk = jax.jit(jax.vmap(lambda x, s: env.capsule_clearance(kinematics.forward_kinematics(env.arm, x), s),
                          (0, None)))
    return np.asarray(fk(q, scene))


# ---------------------------------------------------------------------------- golden values
def test_points_at_arclength_golden():
    # Polyline (0,0) -> (3,0) -> (3,0) (repeated) -> (3,4): segment lengths 3, 0, 4, total 7.
    # s = 1.5 is halfway along the first leg; s = 5 is 2 up the last leg; s = 9 clips to 7.
    pts = jnp.array([[0, 0], [3, 0], [3, 0], [3, 4]], jnp.float32)
    out = rrt.points_at_arclength(pts, jnp.array([0.0, 1.5, 3.0, 5.0, 7.0, 9.0, -1.0]))
    expect = np.array([[0, 0], [1.5, 0], [3, 0], [3, 2], [3, 4], [3, 4], [0, 0]], np.float32)
    chex.assert_trees_all_close(out, expect, atol=1e-6)
    chex.assert_trees_all_close(rrt.path_length(pts), 7.0, atol=1e-6)
    # resample(., 3): distances 0, 3.5, 7 -> (0,0), (3,0.5), (3,4).
    chex.assert_trees_all_close(rrt.resample(pts, 3), np.array([[0, 0], [3, 0.5], [3, 4]]), atol=1e-6)


def test_extract_path_follows_parents():
    # Tree 0 <- 1 <- 3 <- 4 (goal) with a side branch 0 <- 2: the path is nodes 0, 1, 3, 4,
    # padded with node 4.
    xy = jnp.arange(12, dtype=jnp.float32).reshape(6, 2)
    tree = rrt.Tree(xy=xy, qpos=jnp.zeros((6, 7)), parent=jnp.array([0, 0, 0, 1, 3, 0], jnp.int32),
                    count=jnp.int32(5), goal_node=jnp.int32(4))
    p = rrt.extract_path(tree)
    assert bool(p.found) and int(p.num_nodes) == 4
    chex.assert_trees_all_close(p.path_xy, xy[jnp.array([0, 1, 3, 4, 4, 4])])
    none = rrt.extract_path(tree.replace(goal_node=jnp.int32(-1)))
    assert not bool(none.found) and int(none.num_nodes) == 1


def test_other_goal_gap_golden(env, scene):
    # Gripper at (0.65, -0.30): 0.23 m from goal 0, 0.05 from goal 1, 0.13 from goal 2; minus
    # the tolerance 0.03; its own goal (2) is +inf.
    gap = rrt.other_goal_gap(env, scene, jnp.int32(2), jnp.array([0.65, -0.30]))
    chex.assert_trees_all_close(gap[:2], np.array([0.20, 0.02]), atol=1e-5)
    assert np.isinf(gap[2])


def test_block_tridiagonal_solve_matches_dense():
    rng = np.random.default_rng(0)
    t, n, c = 6, 7, -0.8
    a = rng.normal(size=(t, n, n))
    diag = np.einsum("tij,tkj->tik", a, a) + 2.5 * np.eye(n)  # SPD blocks, diagonally dominant
    dense = np.zeros((t * n, t * n))
    for i in range(t):
        dense[i * n:(i + 1) * n, i * n:(i + 1) * n] = diag[i]
        if i + 1 < t:
            dense[i * n:(i + 1) * n, (i + 1) * n:(i + 2) * n] = c * np.eye(n)
            dense[(i + 1) * n:(i + 2) * n, i * n:(i + 1) * n] = c * np.eye(n)
    b = rng.normal(size=(t, n))
    x = optimise.solve_block_tridiagonal(jnp.asarray(diag, jnp.float32), jnp.float32(c),
                                         jnp.asarray(b, jnp.float32))
    np.testing.assert_allclose(np.asarray(x).ravel(), np.linalg.solve(dense, b.ravel()), atol=1e-4)


def test_normal_equations_match_autodiff_of_the_full_residual(env, planned):
    # Parity with a dense reference: J of the whole residual vector by jax.jacfwd, and grad C.
    _, _, init, problem, _ = planned
    q = jnp.asarray(init)
    diag, off, grad = jax.jit(lambda q: optimise.normal_equations(env, CONFIG, problem, q))(q)
    jac = jax.jit(jax.jacfwd(lambda x: optimise.residuals(env, CONFIG, problem, x.reshape(q.shape))))(q.ravel())
    h = np.asarray(jac.T @ jac)
    t = q.shape[0]
    for i in range(t):
        np.testing.assert_allclose(diag[i], h[7 * i:7 * i + 7, 7 * i:7 * i + 7], rtol=1e-3, atol=1e-3)
        if i + 1 < t:
            np.testing.assert_allclose(h[7 * i:7 * i + 7, 7 * i + 7:7 * i + 14], off * np.eye(7), atol=1e-4)
    np.testing.assert_allclose(grad, jax.jit(jax.grad(lambda x: optimise.cost(env, CONFIG, problem, x)))(q),
                               rtol=1e-3, atol=1e-4)


# ---------------------------------------------------------------------------- RRT
def test_rrt_finds_a_path_around_the_obstacle(env, scene, planned):
    state, plan, _, _, _ = planned
    q0, xy0, goal = state.data.qpos, state.obs.gripper_pos, scene.goal_pos[1]
    check = jax.jit(lambda q, a, b: rrt.check_edge(env, scene, jnp.int32(1), q, a, b, 40, 10))
    # The straight line from start to goal hits the obstacle.
    _, straight, _, _ = check(q0, xy0, goal)
    assert straight < 0
    assert bool(plan.found)
    n = int(plan.num_nodes)
    path = plan.path_xy[:n]
    chex.assert_trees_all_close(path[0], xy0)
    chex.assert_trees_all_close(path[-1], goal, atol=1e-5)
    assert rrt.path_length(path) > np.linalg.norm(goal - xy0) + 0.01  # a detour
    # Every edge, re-checked 4x finer from the stored parent configuration, keeps the margin.
    for i in range(n - 1):
        _, clear, goal_gap, err = check(plan.path_qpos[i], path[i], path[i + 1])
        assert clear > CONFIG.rrt_margin - 2e-3, (i, clear)
        assert goal_gap > 0 and err < rrt.IK_TOLERANCE
    chex.assert_tree_all_finite(plan)


def test_rrt_is_deterministic_and_checks_key_reuse(env, scene):
    state = env.reset_to(scene, 1)
    small = CONFIG.replace(tree_size=16, rrt_iterations=16)
    f = jax.jit(lambda key: rrt.plan(env, scene, state.data.qpos, state.obs.gripper_pos, jnp.int32(1), key, small))
    with jax.debug_key_reuse(True):
        a = f(jax.random.PRNGKey(3))
    b = f(jax.random.PRNGKey(3))
    c = f(jax.random.PRNGKey(4))
    chex.assert_trees_all_equal(a, b)
    assert not np.array_equal(a.tree.xy, c.tree.xy)
    chex.assert_shape(a.tree.xy, (16, 2))
    chex.assert_shape(a.tree.qpos, (16, 7))


# ---------------------------------------------------------------------------- optimiser
def test_gauss_newton_lowers_the_cost_monotonically(planned):
    _, _, _, _, result = planned
    cost = np.asarray(result.cost)
    chex.assert_shape(cost, (CONFIG.gn_iterations + 1,))
    assert np.all(np.diff(cost) <= 0), cost
    assert cost[-1] < 0.9 * cost[0], cost
    assert np.asarray(result.accepted).sum() >= CONFIG.gn_iterations // 2


def test_gauss_newton_gives_a_smooth_collision_free_trajectory(env, scene, planned):
    _, _, init, problem, result = planned
    q = np.asarray(result.qpos)
    # Smoother: the sum of squared joint steps drops below the RRT path's.
    assert np.sum(np.diff(q, axis=0) ** 2) < np.sum(np.diff(np.asarray(init), axis=0) ** 2)
    # The env's collision check passes at and between the waypoints (joint-space interpolation).
    assert dense_clearance(env, scene, jnp.asarray(q)).min() > 0
    kin = jax.jit(jax.vmap(lambda x: kinematics.forward_kinematics(env.arm, x)))(jnp.asarray(q))
    # On the plane (2 mm), pointing down (2 mrad), from the start to the goal (5 mm).
    assert np.abs(np.asarray(kin.tool_pos[:, 2]) - env.config.plane_height).max() < 2e-3
    assert np.abs(np.asarray(jax.vmap(kinematics.pointing_error)(kin.tool_rot))).max() < 2e-3
    assert np.linalg.norm(kin.tool_pos[0, :2] - problem.start_xy) < 5e-3
    assert np.linalg.norm(kin.tool_pos[-1, :2] - problem.goal_xy) < 5e-3
    jr = np.asarray(env.arm.joint_range)
    assert np.all(q >= jr[:, 0]) and np.all(q <= jr[:, 1])


# ---------------------------------------------------------------------------- dataset
def test_kept_trajectories_replay_collision_free_to_their_goal(env, dataset):
    """Replays the stored actions open loop through env.step from env.reset_to."""
    d = dataset
    assert d.num_trajectories == 6
    c = env.config

    @jax.jit
    @jax.vmap
    def rollout(goal_pos, obstacle_pos, obstacle_radius, start_pos, goal_index, actions):
        scene = env_lib.Scene(goal_pos=goal_pos, obstacle_pos=obstacle_pos,
                              obstacle_radius=obstacle_radius, start_pos=start_pos)
        state = env.reset_to(scene, goal_index)

        def step(s, a):
            n = env.step(s, a)
            return n, (s.obs.gripper_pos, n.metrics, n.obs.goal_dist[goal_index], n.done)

        return state.obs.arm_clearance, jax.lax.scan(step, state, actions)[1]

    clear0, (pos, metrics, goal_dist, done) = rollout(
        d.goal_pos, d.obstacle_pos, d.obstacle_radius, d.start_pos, d.goal_index, d.action)
    assert np.all(np.asarray(clear0) >= 0)
    for i, n in enumerate(d.length):
        assert 1 <= n <= c.episode_length
        np.testing.assert_allclose(pos[i, :n], d.gripper_pos[i, :n], atol=1e-5)
        assert np.all(metrics["collision"][i, :n] == 0)
        assert np.all(metrics["boundary"][i, :n] == 0)
        assert np.all(done[i, :n - 1] == 0) and done[i, n - 1] == 1  # ends at the last sample
        assert metrics["goal_reached"][i, n - 1] == 1
        assert goal_dist[i, n - 1] < c.goal_tolerance
        assert np.all(d.arm_clearance[i, :n] >= 0)
    speed = np.linalg.norm(d.action, axis=-1)
    assert speed.max() <= c.max_speed + 1e-5
    # The action moves the gripper from sample t to sample t + 1, up to the controller's
    # tracking error (its DLS damping; about 0.013 m/s typically, 10% of the speed).
    nxt = np.concatenate([d.gripper_pos[:, 1:], d.gripper_pos[:, :1]], axis=1)
    nxt[np.arange(len(d.length)), d.length - 1] = d.final_gripper_pos
    tracking = np.linalg.norm((nxt - d.gripper_pos) / c.dt - d.action, axis=-1)[d.mask]
    assert tracking.max() < 0.05, tracking.max()
    # Consecutive samples one env step apart at the configured speed (slower only near the goal).
    steps = np.linalg.norm(np.diff(d.gripper_pos, axis=1), axis=-1)[d.mask[:, 1:]]
    assert np.median(steps) == pytest.approx(CONFIG.speed * c.dt, rel=0.05)
    # Samples hold the env's own observation fields.
    s = d.samples()
    chex.assert_shape(s["action"], (int(d.length.sum()), 2))
    np.testing.assert_allclose(np.linalg.norm(s["rot"], axis=-1), 1.0, atol=1e-5)
    meta = d.meta
    assert meta.attempted == d.num_trajectories + sum(v for _, v in meta.discarded)
    # Problems start over the configured box, not the env's start box alone.
    (x0, x1), (y0, y1) = CONFIG.start_x_range, CONFIG.start_y_range
    assert np.all((d.start_pos[:, 0] >= x0) & (d.start_pos[:, 0] <= x1))
    assert np.all((d.start_pos[:, 1] >= y0) & (d.start_pos[:, 1] <= y1))


def test_dart_replay_records_the_correction_from_where_the_noise_led(env, scene):
    """With noise the env executes the tracking action plus noise, and the recorded action is
    the clean correction toward the next reference point from the gripper's actual position."""
    c = env.config
    state = env.reset_to(scene, jnp.asarray(1))
    goal = scene.goal_pos[1]
    reference = state.obs.gripper_pos + jnp.linspace(0.0, 1.0, 12)[:, None] * 0.12 * (goal - state.obs.gripper_pos)
    replay = jax.jit(lambda s, r, k, noise: ds.replay(env, s, r, k, noise))  # one program for both
    clean = replay(state, reference, jax.random.PRNGKey(2), 0.0)
    noisy = replay(state, reference, jax.random.PRNGKey(2), 0.5)
    want = (reference[1:] - noisy.obs.gripper_pos) / c.dt
    want = want * np.minimum(1.0, c.max_speed / np.linalg.norm(want, axis=-1, keepdims=True))
    np.testing.assert_allclose(noisy.action, want, atol=1e-5)
    # The noise moved the gripper off the clean replay's path, and the labels steer back.
    assert float(jnp.abs(noisy.next_gripper_pos - clean.next_gripper_pos).max()) > 2e-3
    executed = (noisy.next_gripper_pos - noisy.obs.gripper_pos) / c.dt
    assert float(jnp.linalg.norm(executed - noisy.action, axis=-1).mean()) > 0.02


def test_generate_does_not_depend_on_the_batch_size(env, dataset):
    other = ds.generate(env, jax.random.PRNGKey(7), 3, CONFIG.replace(batch_size=4), seed=7)
    np.testing.assert_array_equal(other.problem_index, dataset.problem_index[:3])
    for name in ("action", "gripper_pos", "length"):
        np.testing.assert_allclose(getattr(other, name), getattr(dataset, name)[:3], atol=1e-5)


def test_batch_core_compiles_once_and_is_finite(env):
    core = ds.make_generate_batch(env, CONFIG.replace(batch_size=4))  # shared with the test above
    keys = ds.problem_keys(jax.random.PRNGKey(1), 0, 4)
    out = core(keys)
    core(ds.problem_keys(jax.random.PRNGKey(1), 4, 4))
    assert core.jitted._cache_size() == 1
    chex.assert_tree_all_finite(out.gn_cost)
    chex.assert_shape(out.gripper_pos, (4, env.config.episode_length, 2))
    chex.assert_shape(out.qpos, (4, env.config.episode_length, 7))


def test_dataset_round_trip(dataset, tmp_path):
    path = files.save(dataset, tmp_path / "d.npz")
    loaded = files.load(path, expected_env_config=env_lib.default_config())
    chex.assert_trees_all_equal(loaded.arrays(), dataset.arrays())
    assert loaded.meta == dataset.meta
    head = files.read_header(path)
    assert head["format_version"] == files.FORMAT_VERSION and head["seed"] == 7
    assert head["sha256"] == files.checksum(dataset.arrays())
    assert head["dataset_config"] == json.loads(json.dumps(dataclasses.asdict(CONFIG)))
    assert np.load(path)["action"].shape == dataset.action.shape  # plain numpy can read it
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]  # no temporary file left behind


def test_save_refuses_to_overwrite(dataset, tmp_path):
    path = files.save(dataset, tmp_path / "d.npz")
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="overwrite"):
        files.save(dataset, path)
    assert path.read_bytes() == before
    files.save(dataset, path, overwrite=True)
    files.load(path)


def test_flipped_byte_is_detected(dataset, tmp_path):
    path = files.save(dataset, tmp_path / "d.npz")
    raw = path.read_bytes()
    with zipfile.ZipFile(path) as z:
        members = {i.filename: i for i in z.infolist()}
    # Inside the header's data, inside the largest array's data, in the zip's own records
    # (local header, central directory, end record), and in the checksum trailer.
    spots = [5, len(raw) // 2, len(raw) - 80, len(raw) - 70, len(raw) - 10]
    for name in (files.HEADER_NAME, max(members, key=lambda n: members[n].compress_size)):
        info = members[name]
        spots.append(info.header_offset + 30 + len(name) + info.compress_size // 2)
    for at in spots:
        bad = bytearray(raw)
        bad[at] ^= 0x01
        flipped = tmp_path / f"flip{at}.npz"
        flipped.write_bytes(bytes(bad))
        with pytest.raises(ValueError, match=f"flip{at}.npz"):
            files.load(flipped)


def test_stale_checksum_is_detected(dataset, tmp_path):
    # Rewrite one array with a changed value but keep the old header: only sha256 catches it.
    path = files.save(dataset, tmp_path / "d.npz")
    bad = tmp_path / "bad.npz"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(bad, "w") as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename == "action.npy":
                a = np.load(path)["action"].copy()
                a[0, 0, 0] += 1e-3
                buf = io.BytesIO()
                np.lib.format.write_array(buf, a)
                data = buf.getvalue()
            dst.writestr(info.filename, data)
        dst.comment = src.comment
    files.seal_file(bad)  # a valid whole-file checksum: only the arrays' sha256 can catch it
    with pytest.raises(ValueError, match="bad.npz: checksum mismatch"):
        files.load(bad)
    # Without resealing, the whole-file checksum fails first.
    bad.write_bytes(bad.read_bytes()[:-1] + b"x")
    with pytest.raises(ValueError, match="bad.npz: file checksum mismatch"):
        files.load(bad)


def _rewrite_header(src, dst, **changes):
    with zipfile.ZipFile(src) as z, zipfile.ZipFile(dst, "w") as out:
        for info in z.infolist():
            data = z.read(info)
            if info.filename == files.HEADER_NAME:
                head = json.loads(data)
                for k, v in changes.items():
                    head[k] = v(head[k]) if callable(v) else v
                data = json.dumps(head).encode()
            out.writestr(info.filename, data)
        out.comment = z.comment
    files.seal_file(dst)


def test_other_format_version_is_refused(dataset, tmp_path):
    path = files.save(dataset, tmp_path / "d.npz")
    _rewrite_header(path, tmp_path / "v2.npz", format_version=files.FORMAT_VERSION + 1)
    with pytest.raises(ValueError, match=r"v2.npz.*version 2"):
        files.load(tmp_path / "v2.npz")


def test_env_config_mismatch_is_refused(dataset, tmp_path):
    path = files.save(dataset, tmp_path / "d.npz")
    with pytest.raises(ValueError, match="d.npz.*env config.*max_speed"):
        files.load(path, expected_env_config=env_lib.default_config().replace(max_speed=0.2))


def test_not_a_dataset_is_refused(tmp_path):
    path = tmp_path / "junk.npz"
    path.write_bytes(os.urandom(256))
    with pytest.raises(ValueError, match="junk.npz"):
        files.load(path)


# ---------------------------------------------------------------------------- config
@pytest.mark.parametrize("field,value", [
    ("tree_size", 1), ("rrt_iterations", 0), ("waypoints", 2), ("rrt_step", 0.0),
    ("goal_bias", 1.5), ("damping_up", 1.0), ("damping_down", 1.0), ("speed", float("nan")),
    ("batch_size", 2.5), ("weight_posture", -1.0), ("batch_size", 2**31), ("tree_size", 2**31), ("waypoints", 2**40),
])
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"DatasetConfig.{field}="):
        DatasetConfig(**{field: value}).validate()


def test_config_checked_against_the_env():
    with pytest.raises(ValueError, match="max_speed"):
        DatasetConfig(speed=0.2).check_env(env_lib.default_config())
    with pytest.raises(ValueError, match="num_trajectories"):
        ds.generate(env_lib.BaxterReach(), jax.random.PRNGKey(0), 0, CONFIG)


def test_generate_gives_up_after_max_attempts(env):
    with pytest.raises(ds.TooFewKept, match="only 0 of 5 trajectories kept after 0 problems"):
        ds.generate(env, jax.random.PRNGKey(0), 5, CONFIG, max_attempts=0)


@pytest.mark.parametrize("kept_every, stops_after", [(None, 64), (6, 384)])
def test_generate_gives_up_once_the_kept_rate_cannot_reach_the_trajectories(env, monkeypatch, kept_every,
                                                                             stops_after):
    """Options that discard (nearly) every problem end once the kept rate so far, estimated
    high, cannot reach the trajectories asked for within the attempts: after a 64-problem batch
    of none kept, not after the 4 x 100 + 64 attempts; one problem kept in 6 (17%, against the
    22% needed) after six batches of the eight. A stand-in for the planner keeps its problems so."""
    import types

    batches = []

    def core(keys):
        b = keys.shape[0]
        batches.append(b)
        start = 64 * (len(batches) - 1)
        index = np.arange(start, start + b)
        kept = np.zeros(b, bool) if kept_every is None else index % kept_every == 0
        fields = {name: np.zeros((b, 2), np.float32) for name in ds.STEP_FIELDS + ds.TRAJECTORY_FIELDS}
        return types.SimpleNamespace(**fields, reason=np.where(kept, -1, 0).astype(np.int32))

    monkeypatch.setattr(ds, "make_generate_batch", lambda env, config: core)
    with pytest.raises(ds.TooFewKept, match=rf"after {stops_after} problems, too few to reach 100 within 464"):
        ds.generate(env, jax.random.PRNGKey(0), 100, CONFIG.replace(batch_size=64))
    assert 64 * len(batches) <= stops_after + 2 * 64  # the batches in flight at most


def test_cli_writes_a_dataset_and_refuses_to_overwrite(env, tmp_path, capsys, monkeypatch):
    from arbjax.rrt_dataset import __main__ as cli

    # The test config and env instead of new ones, at test_generate_does_not_depend_on_the_batch_size's
    # batch size and noise: its compiled batch is loaded from the compilation cache.
    monkeypatch.setattr(cli, "DatasetConfig", lambda batch_size, replay_noise: CONFIG.replace(
        batch_size=batch_size, replay_noise=replay_noise))
    monkeypatch.setattr(cli.env_lib, "BaxterReach", lambda config: env)
    args = ["--num-trajectories", "2", "--batch-size", "4", "--replay-noise", "0", "--seed", "3", "--out", str(tmp_path)]
    assert cli.main(args) == 0
    path = tmp_path / cli.FILE_NAME
    data = files.load(path)
    assert data.num_trajectories == 2 and data.meta.seed == 3
    assert json.loads((tmp_path / "rrt_dataset.json").read_text())["sha256"] == files.read_header(path)["sha256"]
    out = capsys.readouterr().out
    assert "kept 2 of" in out and "discarded" in out
    before = path.read_bytes()
    assert cli.main(args) == 2
    assert "exists" in capsys.readouterr().err
    assert path.read_bytes() == before
    # A bad --out is refused before any generation, in one line.
    (tmp_path / "file").write_text("x")
    for bad in (tmp_path / "file" / "sub", tmp_path / "file"):
        assert cli.main([*args[:-1], str(bad)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: --out=") and err.count("\n") == 1 and "kept" not in err
    assert cli.main([*args, "--overwrite"]) == 0


def test_cli_overwrite_replaces_only_a_dataset_folder_it_marked(tmp_path, capsys, monkeypatch):
    """--overwrite refuses, before any generation, a folder without the marker (even one that
    holds only a dataset's files) and one another command wrote; nothing there changes."""
    from arbjax.rrt_dataset import __main__ as cli

    monkeypatch.setattr(cli.dataset_lib, "generate", lambda *a, **k: pytest.fail("generation started"))
    unmarked = tmp_path / "unmarked"
    unmarked.mkdir()
    (unmarked / cli.FILE_NAME).write_bytes(b"the user's own file")
    run = tmp_path / "run"
    run.mkdir()
    (run / ".arbjax-output").write_text(json.dumps({"written_by": "arbjax.train"}))
    (run / cli.FILE_NAME).write_bytes(b"x")
    for out, words in ((unmarked, "no .arbjax-output marker"), (run, "written by arbjax.train, not arbjax.rrt_dataset")):
        before = sorted((p.name, p.read_bytes()) for p in out.iterdir())
        assert cli.main(["--num-trajectories", "2", "--out", str(out), "--overwrite"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: --overwrite: ") and err.count("\n") == 1 and words in err, err
        assert sorted((p.name, p.read_bytes()) for p in out.iterdir()) == before


def test_cli_removes_a_kills_temp_files_before_the_generation(tmp_path, monkeypatch):
    """The dataset a kill left half-written (its temp file, hundreds of MB at 24K trajectories)
    goes at the next start, before the hours of generation, not after them."""
    import subprocess
    import sys

    from arbjax import errors
    from arbjax.rrt_dataset import __main__ as cli

    out = errors.claim_output_folder(tmp_path / "ds", cli.WRITER, "--out")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid no process has now
    stale = out / f".{cli.FILE_NAME}.{dead.pid}.k2j3.tmp"
    stale.write_bytes(b"PK half a zip")

    def generate(*args, **kwargs):
        raise RuntimeError(f"generation started; the temp file {'is still there' if stale.exists() else 'is gone'}")

    monkeypatch.setattr(cli.dataset_lib, "generate", generate)
    with pytest.raises(RuntimeError, match="the temp file is gone"):
        cli.main(["--num-trajectories", "2", "--batch-size", "4", "--out", str(out)])


@pytest.mark.parametrize("argv, words", [
    (["--num-trajectories", "0"], "--num-trajectories=0: must be an integer in [1, 2147483647]"),
    (["--num-trajectories", str(10**10)], f"--num-trajectories={10**10}: must be an integer in [1, 2147483647]"),
    (["--seed", str(2**63)], f"--seed={2**63}: must be an integer in [-2**63, 2**63) (a PRNG seed is an int64)"),
    (["--batch-size", "0"], "--batch-size=0: must be an integer in [1, 2147483647]"),
    (["--replay-noise", "-1e-3"], "--replay-noise=-0.001: must be a finite number >= 0"),
    (["--batch-size", str(10**8)], "--batch-size=100000000: a batch needs about 27939.7 GiB (~300 kB a problem), "
                                   "more than 80% of this machine's 16.0 GiB allows"),
])
def test_cli_flags_are_checked_and_named_before_any_generation(tmp_path, capsys, monkeypatch, argv, words):
    from arbjax.rrt_dataset import __main__ as cli
    from arbjax.run import memory

    monkeypatch.setattr(cli.dataset_lib, "generate", lambda *a, **k: pytest.fail("generation started"))
    monkeypatch.setattr(memory, "machine_bytes", lambda: 16 * 2**30)  # a CPU machine of 16 GiB
    monkeypatch.setattr(cli.jax, "default_backend", lambda: "cpu")
    assert cli.main([*argv, "--out", str(tmp_path / "ds")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {words}") and err.count("\n") == 1, err
    assert not (tmp_path / "ds").exists()


def test_cli_says_in_one_line_when_the_problems_yield_too_few_trajectories(tmp_path, capsys, monkeypatch):
    """`generate`'s TooFewKept (every problem discarded within its attempts) is one line that
    names the options, and nothing is written."""
    from arbjax.rrt_dataset import __main__ as cli

    def generate(*args, **kwargs):
        raise ds.TooFewKept("only 0 of 2 trajectories kept after 12 problems (discarded: {'goal_not_reached': 12})")

    monkeypatch.setattr(cli.dataset_lib, "generate", generate)
    assert cli.main(["--num-trajectories", "2", "--replay-noise", "1e30", "--out", str(tmp_path / "ds")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[-1] == ("error: only 0 of 2 trajectories kept after 12 problems (discarded: {'goal_not_reached': 12}): "
                       "nothing written; the options discard (nearly) every problem (--replay-noise=1e+30, "
                       "--scene=paper)"), err
    assert not (tmp_path / "ds" / cli.FILE_NAME).exists()
