"""Tests of arbjax.task.intent: golden values, recursion against the batch formula, scene probes."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arbjax.task import intent

STEP = 0.015  # one 0.1 s step at the top speed 0.15 m/s


def scene_goals(spacing: float) -> jax.Array:
    """Three goals `spacing` apart along the far edge of the 50 cm table."""
    return jnp.array([[0.25 - spacing, 0.45], [0.25, 0.45], [0.25 + spacing, 0.45]])


START = jnp.array([0.25, 0.10])  # behind the obstacle, 35 cm from the middle goal


@jax.jit
def run_filter(trajectory, goals, config, prior=None):
    """Scores after each of x_0 .. x_T, by `init` then `update` in a scan."""
    state = intent.init(goals, trajectory[0], config, prior)

    def step(state, pos):
        state = intent.update(state, pos, config)
        return state, intent.scores(state, config)

    _, later = jax.lax.scan(step, state, trajectory[1:])
    return jnp.concatenate([intent.scores(state, config)[None], later])


def straight_path(start, goal, num_steps, step=STEP):
    direction = (goal - start) / jnp.linalg.norm(goal - start)
    return start + step * jnp.arange(num_steps + 1)[:, None] * direction


def test_golden_two_goals():
    # S = (0, 0), goals g1 = (0, 1), g2 = (1, 0); the path goes up to U = (0, 0.5) in two
    # steps of 0.25. V_1(S) = V_2(S) = 1, V_1(U) = 0.5, V_2(U) = sqrt(1.25) = 1.118034.
    # With l = max_speed * dt = 0.5 * 0.5 = 0.25, C = 2 * 0.25^2 / 0.25 = 0.5: a straight
    # top-speed path costs its length. C is common to both goals, so with beta = 2
    # logit_1 - logit_2 = 2 * (1.118034 - 0.5) = 1.236068 and
    # P(g1) = 1 / (1 + exp(-1.236068)) = 0.774879.
    config = intent.IntentConfig(beta=2.0, eps=1e-6, max_speed=0.5, dt=0.5)
    goals = jnp.array([[0.0, 1.0], [1.0, 0.0]])
    path = jnp.array([[0.0, 0.0], [0.0, 0.25], [0.0, 0.5]])
    np.testing.assert_allclose(intent.trajectory_cost(path, config), 0.5, rtol=1e-6)
    np.testing.assert_allclose(intent.cost_to_go(path[-1], goals), [0.5, 1.118034], rtol=1e-6)
    expected = [0.774879, 0.225121]
    np.testing.assert_allclose(intent.batch_posterior(path, goals, config), expected, atol=1e-6)
    np.testing.assert_allclose(run_filter(path, goals, config)[-1], expected, atol=1e-6)


@pytest.mark.slow
def test_recursive_matches_batch_on_random_walks():
    config = intent.default_config()
    num_paths, num_steps = 16, 60
    key_goals, key_start, key_steps, key_prior = jax.random.split(jax.random.key(0), 4)
    goals = jax.random.uniform(key_goals, (num_paths, 3, 2), maxval=0.5)
    starts = jax.random.uniform(key_start, (num_paths, 2), maxval=0.5)
    steps = 0.01 * jax.random.normal(key_steps, (num_paths, num_steps, 2))
    paths = jnp.concatenate([starts[:, None], starts[:, None] + jnp.cumsum(steps, axis=1)], axis=1)
    priors = jax.random.uniform(key_prior, (num_paths, 3), minval=0.05)
    priors = priors / jnp.sum(priors, axis=1, keepdims=True)

    recursive = jax.vmap(run_filter, in_axes=(0, 0, None, 0))(paths, goals, config, priors)
    chex.assert_shape(recursive, (num_paths, num_steps + 1, 3))
    for t in (0, 1, 7, 30, num_steps):
        batch = jax.jit(jax.vmap(intent.batch_posterior, in_axes=(0, 0, None, 0)))(
            paths[:, : t + 1], goals, config, priors
        )
        chex.assert_trees_all_close(recursive[:, t], batch, atol=2e-5)
    # The walks must actually move the posterior for the comparison to mean anything.
    assert float(jnp.max(jnp.abs(recursive[:, -1] - priors))) > 0.3


def test_uniform_prior_at_start_and_given_prior_is_used():
    config = intent.default_config()
    goals = scene_goals(0.18)
    np.testing.assert_allclose(
        intent.scores(intent.init(goals, START, config), config), [1 / 3] * 3, atol=1e-7
    )
    state = intent.init(goals, START, config, prior=jnp.array([2.0, 1.0, 1.0]))
    np.testing.assert_allclose(intent.scores(state, config), [0.5, 0.25, 0.25], atol=1e-6)


@pytest.mark.parametrize("spacing", [0.15, 0.2])
@pytest.mark.parametrize("goal", [0, 1, 2])
def test_posterior_concentrates_when_heading_straight_at_a_goal(spacing, goal):
    config = intent.default_config()
    goals = scene_goals(spacing)
    num_steps = int(jnp.floor(jnp.linalg.norm(goals[goal] - START) / STEP))
    probs = run_filter(straight_path(START, goals[goal], num_steps), goals, config)
    belief = probs[:, goal]
    # Rising until it meets the clip at 1 - eps.
    assert bool(jnp.all(jnp.diff(belief) >= 0)), belief
    # Fig. 2's levels (arbjax.task.intent, Temperature): after 7 steps (10.5 cm) still open, about
    # even at half way (0.50-0.81 here), confident at the object.
    assert float(belief[1]) < 0.4, belief[1]
    assert float(belief[7]) < 0.6, belief[7]
    assert 0.45 < float(belief[len(belief) // 2]) < 0.85, belief[len(belief) // 2]
    assert float(belief[-1]) > 0.9
    assert bool(jnp.all(jnp.argmax(probs[1:], axis=1) == goal))


def test_no_single_step_saturates():
    config = intent.default_config()
    goals = scene_goals(0.15)
    angles = jnp.linspace(0.0, 2 * jnp.pi, 72, endpoint=False)
    ends = START + STEP * jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=1)
    state = intent.init(goals, START, config)
    probs = jax.vmap(lambda p: intent.scores(intent.update(state, p, config), config))(ends)
    # Worst case is a sideways step, which gains 1.5 cm * sin(23 deg) = 5.9 mm towards one
    # side goal and loses as much to the other: 0.39 at beta = 30 / m.
    assert float(jnp.max(probs)) < 0.45


@pytest.mark.slow
def test_coincident_start_and_goal_and_zero_motion_are_finite():
    config = intent.default_config()
    goals = scene_goals(0.18)
    state = intent.init(goals, goals[1], config)
    for _ in range(3):
        state = intent.update(state, goals[1], config)
    probs = intent.scores(state, config)
    chex.assert_tree_all_finite(state)
    np.testing.assert_allclose(probs, [1 / 3] * 3, atol=1e-6)
    path = jnp.stack([goals[1]] * 4)
    np.testing.assert_allclose(intent.batch_posterior(path, goals, config), probs, atol=1e-6)

    def belief_after_step(pos):
        return intent.scores(intent.update(intent.init(goals, goals[1], config), pos, config), config)

    chex.assert_tree_all_finite(jax.jacobian(belief_after_step)(goals[1]))
    chex.assert_tree_all_finite(jax.grad(lambda p: intent.batch_posterior(p, goals, config)[1])(path))


def test_scores_never_reach_zero_or_one():
    config = intent.IntentConfig(beta=1e4, eps=1e-3)
    goals = scene_goals(0.18)
    path = straight_path(START, goals[0], 20)
    probs = run_filter(path, goals, config)
    assert float(jnp.min(probs)) > 0.0
    assert float(jnp.max(probs)) < 1.0
    # The unclipped posterior is (1, 0, 0) to float32; clipped it is (0.999, 0.001, 0.001),
    # which sums to 1.001 and renormalises to (0.998002, 0.000999, 0.000999).
    np.testing.assert_allclose(probs[-1], [0.998002, 0.000999, 0.000999], atol=1e-6)
    np.testing.assert_allclose(jnp.sum(probs, axis=1), 1.0, atol=1e-6)


def test_beta_zero_keeps_the_prior():
    config = intent.IntentConfig(beta=0.0)
    goals = scene_goals(0.18)
    probs = run_filter(straight_path(START, goals[0], 10), goals, config)
    np.testing.assert_allclose(probs, jnp.full((11, 3), 1 / 3), atol=1e-6)


def test_vmap_over_episodes_and_over_beta():
    config = intent.default_config()
    batch = 8
    key_start, key_pos = jax.random.split(jax.random.key(1))
    goals = jnp.broadcast_to(scene_goals(0.18), (batch, 3, 2))
    starts = jax.random.uniform(key_start, (batch, 2), maxval=0.5)
    new_pos = starts + 0.015 * jax.random.normal(key_pos, (batch, 2))

    states = jax.jit(jax.vmap(intent.init, in_axes=(0, 0, None)))(goals, starts, config)
    states = jax.jit(jax.vmap(intent.update, in_axes=(0, 0, None)))(states, new_pos, config)
    probs = jax.jit(jax.vmap(intent.scores, in_axes=(0, None)))(states, config)
    chex.assert_shape(states.log_posterior, (batch, 3))
    chex.assert_shape(states.pos, (batch, 2))
    chex.assert_shape(probs, (batch, 3))
    chex.assert_tree_all_finite(probs)

    betas = jnp.array([0.0, 100.0, 250.0, 500.0])
    axes = intent.IntentConfig(beta=0, eps=None, max_speed=None, dt=None, clearance=None)
    path = straight_path(START, scene_goals(0.18)[2], 5)
    swept = jax.jit(jax.vmap(intent.batch_posterior, in_axes=(None, None, axes)))(
        path, scene_goals(0.18), config.replace(beta=betas)
    )
    chex.assert_shape(swept, (4, 3))
    assert bool(jnp.all(jnp.diff(swept[:, 2]) > 0))


def test_jit_does_not_retrace():
    config = intent.default_config()
    goals = scene_goals(0.18)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(state, pos, config):
        state = intent.update(state, pos, config)
        return state, intent.scores(state, config)

    state = intent.init(goals, START, config)
    for k in range(4):
        state, probs = step(state, START + jnp.array([0.0, STEP * (k + 1)]), config)
    # A new beta is a new traced value, not a new trace.
    step(state, START, config.replace(beta=100.0))
    chex.assert_shape(probs, (3,))


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"beta": -1.0}, "beta"),
        ({"eps": 0.0}, "eps"),
        ({"eps": 0.5}, "eps"),
        ({"eps": -0.1}, "eps"),
        ({"max_speed": 0.0}, "max_speed"),
        ({"dt": -0.1}, "dt"),
    ],
)
def test_config_validation_names_the_bad_value(kwargs, name):
    ((field, value),) = kwargs.items()
    with pytest.raises(ValueError, match=f"{name}.*{value}"):
        intent.IntentConfig(**kwargs)
    with pytest.raises(ValueError, match=name):
        intent.default_config().replace(**kwargs)


def test_user_evidence_reads_the_command_not_the_executed_step():
    """`update_step`: with evidence "user" a step the user commanded toward goal 0 is evidence
    for goal 0 even where the gripper was held still (the robot led elsewhere); with "path"
    only the executed step counts."""
    goals = scene_goals(0.18)
    user, path = intent.IntentConfig(evidence="user"), intent.IntentConfig(evidence="path")
    toward_0 = STEP * (goals[0] - START) / jnp.linalg.norm(goals[0] - START)
    for config in (user, path):
        state = intent.init(goals, START, config)
        held = intent.update_step(state, START, toward_0, config)
        np.testing.assert_array_equal(held.pos, START)
        b = intent.scores(held, config)
        if config.evidence == "user":
            np.testing.assert_allclose(b, intent.scores(intent.update(state, START + toward_0, config), config))
            assert b[0] > b[1] > b[2]
        else:
            np.testing.assert_allclose(b, jnp.full(3, 1 / 3), atol=1e-6)
    # Where the gripper goes where it is told, the two readings agree.
    moved_user = intent.update_step(intent.init(goals, START, user), START + toward_0, toward_0, user)
    moved_path = intent.update_step(intent.init(goals, START, path), START + toward_0, toward_0, path)
    np.testing.assert_allclose(intent.scores(moved_user, user), intent.scores(moved_path, path), atol=1e-6)
    with pytest.raises(ValueError, match="evidence"):
        intent.IntentConfig(evidence="gaze")


def _polygon_geodesic(x, g, centre, r, n=720):
    """Independent reference: the shortest path from x to g around a disk, over the visibility
    graph of a fine polygon circumscribing it (the taut string hugs the polygon)."""
    x, g, centre = (np.asarray(v, np.float64) for v in (x, g, centre))
    big = r / np.cos(np.pi / n)
    angles = 2 * np.pi * np.arange(n) / n
    verts = centre + big * np.stack([np.cos(angles), np.sin(angles)], -1)

    def clear(p, q):  # the segment p-q keeps out of the disk
        d = q - p
        t = np.clip(np.dot(centre - p, d) / max(np.dot(d, d), 1e-300), 0, 1)
        return np.linalg.norm(p + t * d - centre) >= r * (1 - 1e-9)

    if clear(x, g):
        return np.linalg.norm(g - x)
    side = np.linalg.norm(verts[1] - verts[0])
    from_x = [i for i in range(n) if clear(x, verts[i])]
    to_g = [j for j in range(n) if clear(verts[j], g)]
    best = np.inf
    for i in from_x:
        for j in to_g:
            steps = abs(i - j)
            best = min(best, np.linalg.norm(verts[i] - x) + side * min(steps, n - steps) + np.linalg.norm(g - verts[j]))
    return best


@pytest.mark.parametrize("x, g", [((-0.2, 0.0), (0.2, 0.0)), ((-0.2, 0.01), (0.15, -0.05)),
                                  ((-0.1, -0.2), (0.12, 0.18)), ((-0.2, 0.0), (-0.1, 0.2))])
def test_cost_to_go_around_the_obstacle_matches_a_polygon_visibility_graph(x, g):
    """The closed-form taut string against a 720-gon's shortest path (and the straight line
    where the obstacle is not in the way)."""
    centre, r = np.array([0.0, 0.0]), 0.05
    got = float(intent.cost_to_go(jnp.asarray(x), jnp.asarray([g]), jnp.array([0.0, 0.0, r]))[0])
    assert got == pytest.approx(_polygon_geodesic(x, g, centre, r), abs=2e-4)
    assert got >= float(intent.cost_to_go(jnp.asarray(x), jnp.asarray([g]))[0]) - 1e-7


def test_cost_to_go_is_finite_inside_the_disk_and_differentiable():
    goals = jnp.array([[0.2, 0.0], [0.0, 0.2]])
    disk = jnp.array([0.0, 0.0, 0.05])
    for pos in (jnp.array([0.01, 0.0]), jnp.array([0.0, 0.0]), jnp.array([-0.2, 0.0])):
        value = intent.cost_to_go(pos, goals, disk)
        grad = jax.jacfwd(lambda p: intent.cost_to_go(p, goals, disk))(pos)
        assert np.all(np.isfinite(value)) and np.all(np.isfinite(grad))


def test_the_obstacle_detour_is_no_evidence_against_the_goal_behind_it():
    """Beside the obstacle on the way to the middle goal (Fig. 2e's point): with the
    straight-line cost-to-go the sidestep counts as evidence for the side goal (0.66 against
    0.30); around the obstacle the middle and the side goal stay even, as Fig. 2e's 0.445 and
    0.524 are."""
    goals = scene_goals(0.18)
    obstacle = (jnp.array([0.25, 0.27]), jnp.array(0.04))
    beside = jnp.array([0.32, 0.27])

    def scores(cost):
        config = intent.IntentConfig(cost=cost)
        return np.asarray(intent.scores(intent.update(intent.init(goals, START, config, obstacle=obstacle),
                                                      beside, config), config))

    around, straight = scores("obstacle"), scores("euclidean")
    assert abs(around[1] - around[2]) < 0.1 and around[0] < 0.05
    assert straight[2] > straight[1] + 0.3
    path = jnp.stack([START, jnp.array([0.30, 0.18]), beside])
    np.testing.assert_allclose(intent.batch_posterior(path, goals, intent.IntentConfig(cost="obstacle"), obstacle=obstacle),
                               around, atol=1e-5)
