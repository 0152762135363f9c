"""Tests of arbjax.task.users: each simulated user's statistics against its definition."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from arbjax.task import users

MAX_SPEED = 0.15


@struct.dataclass
class Obs:
    """Stand-in for the environment's observation: only the fields users read."""

    gripper_pos: jax.Array  # (2,)
    goal_pos: jax.Array  # (G, 2)
    obstacle_pos: jax.Array  # (2,)


OBS = Obs(
    gripper_pos=jnp.array([0.25, 0.10]),
    goal_pos=jnp.array([[0.07, 0.45], [0.25, 0.45], [0.43, 0.45]]),
    obstacle_pos=jnp.array([0.25, 0.25]),
)


def towards(speed):
    """Analytic sub-policy: `speed` (m/s) straight at the goal position it is given."""

    def subpolicy(obs, goal_pos):
        direction = goal_pos - obs.gripper_pos
        return speed * direction / jnp.linalg.norm(direction)

    return subpolicy


def config(mode, **kwargs):
    return users.default_config().replace(mode=mode, max_speed=MAX_SPEED, **kwargs)


def episode_fn(user, num_steps, obs=OBS, true_goal=1):
    """One episode on a fixed obs: key -> (actions (T, 2), states (T + 1,))."""

    def episode(key):
        key_init, key_steps = jax.random.split(key)
        state = user.init(key_init, obs, true_goal)

        def step(state, key):
            action, new_state = user.act(key, obs, true_goal, state)
            return new_state, (action, new_state)

        _, (actions, states) = jax.lax.scan(step, state, jax.random.split(key_steps, num_steps))
        states = jax.tree.map(lambda first, rest: jnp.concatenate([first[None], rest]), state, states)
        return actions, states

    return episode


def rollout(user, key, num_episodes, num_steps, **kwargs):
    """`num_episodes` episodes: actions (E, T, 2) and states (E, T + 1)."""
    episode = episode_fn(user, num_steps, **kwargs)
    return jax.jit(jax.vmap(episode))(jax.random.split(key, num_episodes))


@pytest.mark.parametrize("noise", [0.05, 0.1])
def test_noisy_noise_std_is_noise_times_max_speed(noise):
    # The sub-policy asks for 0.2 * max_speed, so clipping needs a noise of 0.8 * max_speed,
    # at least 8 standard deviations: never in 40000 draws.
    sub = towards(0.2 * MAX_SPEED)
    user = users.make_user(config("noisy", noise=noise), sub)
    actions, _ = rollout(user, jax.random.key(0), 200, 200)
    residual = actions.reshape(-1, 2) - sub(OBS, OBS.goal_pos[1])
    sigma = noise * MAX_SPEED
    # 40000 draws: the std estimate is good to 1 / sqrt(2 * 40000) = 0.35 %, the mean to
    # sigma / 200.
    np.testing.assert_allclose(jnp.std(residual, axis=0), [sigma, sigma], rtol=0.02)
    np.testing.assert_allclose(jnp.mean(residual, axis=0), [0.0, 0.0], atol=4 * sigma / 200)
    # Independent across steps.
    x = actions[:, :, 0] - jnp.mean(actions[:, :, 0])
    lag1 = jnp.mean(x[:, 1:] * x[:, :-1]) / jnp.mean(x * x)
    assert abs(float(lag1)) < 0.03


def test_uniform_noise_fills_its_box_with_a_third_of_its_square():
    # Sub-policy 0.2 v toward +y; noise uniform in +-0.5 v per axis: the action stays inside
    # norm sqrt(0.7^2 + 0.5^2) v = 0.86 v < v, so nothing clips; per axis var = (0.5 v)^2 / 3.
    sub = towards(0.2 * MAX_SPEED)
    user = users.make_user(config("noisy", noise=0.5, noise_kind="uniform"), sub)
    actions, _ = rollout(user, jax.random.key(6), 200, 200)
    residual = np.asarray(actions.reshape(-1, 2) - sub(OBS, OBS.goal_pos[1]))
    half = 0.5 * MAX_SPEED
    assert np.abs(residual).max() <= half * (1 + 1e-5)
    assert np.abs(residual).max() > 0.99 * half  # it reaches the box's edges
    np.testing.assert_allclose(residual.std(axis=0), [half / np.sqrt(3)] * 2, rtol=0.02)
    np.testing.assert_allclose(residual.mean(axis=0), [0.0, 0.0], atol=4 * half / 200)
    with pytest.raises(ValueError, match="noise_kind"):
        config("noisy", noise_kind="laplace")


@pytest.mark.parametrize("noise", [0.5, 1.0])
def test_noisy_paper_noise_sizes_clip_as_derived(noise):
    # With a zero sub-policy the action is the noise n ~ N(0, s^2 I), s = noise * v, clipped
    # to norm v. ||n|| is Rayleigh(s), so with S = v^2 / (2 s^2)
    #   E min(||n||, v)^2 = int_0^v r^2 (r / s^2) e^{-r^2 / 2s^2} dr + v^2 e^{-S}
    #                     = [2 s^2 (1 - e^{-S}) - v^2 e^{-S}] + v^2 e^{-S} = 2 s^2 (1 - e^{-S}),
    # half of it per axis: the per-axis std is s * sqrt(1 - e^{-S}),
    # 0.9299 s for noise 0.5 (S = 2) and 0.6273 s for noise 1.0 (S = 0.5).
    user = users.make_user(config("noisy", noise=noise), lambda obs, goal: jnp.zeros(2))
    actions, _ = rollout(user, jax.random.key(1), 200, 200)
    s = noise * MAX_SPEED
    expected = s * np.sqrt(1 - np.exp(-(MAX_SPEED**2) / (2 * s**2)))
    rms = jnp.sqrt(jnp.mean(jnp.square(actions.reshape(-1, 2)), axis=0))
    np.testing.assert_allclose(rms, [expected, expected], rtol=0.02)
    assert float(jnp.max(jnp.linalg.norm(actions, axis=-1))) <= MAX_SPEED * (1 + 1e-6)


def test_straight_points_at_the_goal_at_the_configured_speed():
    user = users.make_user(config("straight", speed_scale=0.5), towards(MAX_SPEED))
    key_pos, key_goal, key_obstacle = jax.random.split(jax.random.key(2), 3)
    positions = jax.random.uniform(key_pos, (64, 2), maxval=0.5)
    goals = jax.random.uniform(key_goal, (64, 3, 2), maxval=0.5)
    obstacles = jax.random.uniform(key_obstacle, (64, 2), maxval=0.5)
    state = user.init(jax.random.key(3), OBS, 0)

    def action(pos, goals, obstacle, true_goal):
        obs = Obs(gripper_pos=pos, goal_pos=goals, obstacle_pos=obstacle)
        return user.act(jax.random.key(4), obs, true_goal, state)[0]

    true_goals = jnp.arange(64) % 3
    acts = jax.jit(jax.vmap(action))(positions, goals, obstacles, true_goals)
    to_goal = goals[jnp.arange(64), true_goals] - positions
    unit = to_goal / jnp.linalg.norm(to_goal, axis=1, keepdims=True)
    np.testing.assert_allclose(acts / jnp.linalg.norm(acts, axis=1, keepdims=True), unit, atol=1e-6)
    np.testing.assert_allclose(jnp.linalg.norm(acts, axis=1), 0.5 * MAX_SPEED, rtol=1e-6)
    # The obstacle is ignored.
    moved = jax.jit(jax.vmap(action))(positions, goals, positions + 0.01, true_goals)
    np.testing.assert_array_equal(moved, acts)
    # At the goal: no motion, no NaN.
    at_goal = action(goals[0, 1], goals[0], obstacles[0], 1)
    np.testing.assert_array_equal(at_goal, jnp.zeros(2))


@pytest.mark.parametrize("toward_user", [False, True])
def test_biased_offset_is_fixed_in_an_episode_and_varies_across_episodes(toward_user):
    bias = 0.05
    sub = towards(MAX_SPEED)
    user = users.make_user(config("biased", bias=bias, bias_toward_user=toward_user), sub)
    num_episodes = 4000
    actions, states = rollout(user, jax.random.key(5), num_episodes, 10)
    offsets = states.offset  # (E, T + 1, 2)
    np.testing.assert_array_equal(offsets, jnp.broadcast_to(offsets[:, :1], offsets.shape))
    # The action is the sub-policy for the misperceived goal, every step.
    expected = jax.vmap(lambda o: sub(OBS, OBS.goal_pos[1] + o))(offsets[:, 0])
    np.testing.assert_allclose(actions, jnp.broadcast_to(expected[:, None], actions.shape), atol=1e-6)
    # Across episodes: uniform in the disc (or the sector) of radius 5 cm, so
    # E ||o||^2 = int_0^R r^2 (2 r / R^2) dr = R^2 / 2.
    first = offsets[:, 0]
    assert float(jnp.max(jnp.linalg.norm(first, axis=1))) <= bias
    np.testing.assert_allclose(jnp.mean(jnp.sum(first**2, axis=1)), bias**2 / 2, rtol=0.03)
    assert len(np.unique(np.asarray(first[:, 0]))) == num_episodes
    if not toward_user:  # the disc: mean 0
        np.testing.assert_allclose(jnp.mean(first, axis=0), [0.0, 0.0], atol=0.002)
        return
    # The sector of half-angle a = pi/4 facing the start (here straight down, -y): every
    # perceived goal is nearer the start than the goal, and E[o] = (2R/3) (sin a / a) (0, -1).
    back = np.array([0.0, -1.0])
    unit = np.asarray(first) / np.linalg.norm(np.asarray(first), axis=1, keepdims=True)
    assert (unit @ back >= np.cos(np.pi / 4) - 1e-5).all()
    start, goal = np.asarray(OBS.gripper_pos), np.asarray(OBS.goal_pos[1])
    assert (np.linalg.norm(goal + np.asarray(first) - start, axis=1) < np.linalg.norm(goal - start)).all()
    a = np.pi / 4
    np.testing.assert_allclose(jnp.mean(first, axis=0), 2 * bias / 3 * np.sin(a) / a * back, atol=0.002)


@pytest.mark.parametrize("lag_prob", [0.0, 0.3, 1.0])
def test_laggy_repeat_frequency_is_lag_prob(lag_prob):
    user = users.make_user(config("laggy", lag_prob=lag_prob, noise=0.5), towards(MAX_SPEED))
    actions, states = rollout(user, jax.random.key(6), 256, 200)
    # Fresh noisy actions never repeat exactly, so equality with the previous action is a lag.
    repeated = jnp.all(actions == states.prev_action[:, :-1], axis=-1)
    # 51200 steps: the frequency is good to sqrt(0.21 / 51200) = 0.002.
    np.testing.assert_allclose(jnp.mean(repeated), lag_prob, atol=0.01)
    if lag_prob == 1.0:  # stuck on the zero action from before the first step
        np.testing.assert_array_equal(actions, jnp.zeros_like(actions))


def test_noop_stop_fraction_is_the_stationary_probability():
    p_stop, p_resume = 0.1, 0.3
    user = users.make_user(config("noop", p_stop=p_stop, p_resume=p_resume, noise=0.5), towards(MAX_SPEED))
    actions, states = rollout(user, jax.random.key(7), 512, 300)
    stopped = states.stopped[:, 1:]
    # Stopped exactly when the action is zero.
    np.testing.assert_array_equal(stopped, jnp.all(actions == 0, axis=-1))
    assert not bool(jnp.any(states.stopped[:, 0]))  # episodes start responding
    # After a burn-in of 50 steps (the chain forgets at rate 1 - p_stop - p_resume = 0.6 per
    # step), the stop fraction is p_stop / (p_stop + p_resume) = 0.25.
    np.testing.assert_allclose(jnp.mean(stopped[:, 50:]), 0.25, atol=0.01)
    # Stretches: a stopped user stays stopped with probability 1 - p_resume = 0.7.
    stay = jnp.sum(stopped[:, 1:] & stopped[:, :-1]) / jnp.sum(stopped[:, :-1])
    np.testing.assert_allclose(stay, 1 - p_resume, atol=0.01)


def test_state_has_one_structure_for_every_mode():
    structures, shapes = [], []
    key_init, key_act = jax.random.split(jax.random.key(8))
    for mode in users.MODES:
        user = users.make_user(config(mode), towards(MAX_SPEED))
        state = user.init(key_init, OBS, 1)
        action, new_state = user.act(key_act, OBS, 1, state)
        chex.assert_shape(action, (2,))
        chex.assert_trees_all_equal_shapes_and_dtypes(state, new_state)
        structures.append(jax.tree.structure(state))
        shapes.append(jax.tree.map(lambda x: (x.shape, x.dtype), state))
    assert all(s == structures[0] for s in structures)
    assert all(s == shapes[0] for s in shapes)


@pytest.mark.slow
def test_switch_matches_each_mode_and_vmaps_over_modes():
    configs = [config(mode) for mode in users.MODES]
    sub = towards(MAX_SPEED)
    select = users.make_user_switch(configs, sub)
    num_steps = 20

    @jax.jit
    def direct(key):
        return jnp.stack([episode_fn(users.make_user(c, sub), num_steps)(key)[0] for c in configs])

    @jax.jit
    def switched(key):
        def episode(index):
            return episode_fn(select(index), num_steps)(key)[0]

        return jax.vmap(episode)(jnp.arange(len(configs)))

    key = jax.random.key(9)
    expected, actions = direct(key), switched(key)
    chex.assert_shape(actions, (len(configs), num_steps, 2))
    chex.assert_tree_all_finite(actions)
    for index, cfg in enumerate(configs):
        np.testing.assert_allclose(actions[index], expected[index], atol=1e-7, err_msg=cfg.mode)


@pytest.mark.slow
def test_no_key_reuse_and_no_retrace():
    sub = towards(MAX_SPEED)
    configs = [config(mode) for mode in users.MODES]
    select = users.make_user_switch(configs, sub)

    # Unbatched episodes: JAX 0.10's checker reports a scan over split keys inside vmap
    # as reuse even when each key is used once.
    @jax.jit
    def every_mode(key):
        keys = jax.random.split(key, 2 * len(configs))
        direct = [
            episode_fn(users.make_user(c, sub), 5)(k)
            for c, k in zip(configs, keys[: len(configs)], strict=True)
        ]
        switched = [episode_fn(select(jnp.int32(i)), 5)(k) for i, k in enumerate(keys[len(configs) :])]
        return direct, switched

    with jax.debug_key_reuse(True):
        every_mode(jax.random.key(11))

    user = users.make_user(config("noisy"), sub)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def act(key, obs, true_goal, state):
        return user.act(key, obs, true_goal, state)

    state = user.init(jax.random.key(13), OBS, 0)
    for k, goal in enumerate([0, 1, 2, 1]):
        _, state = act(jax.random.key(14 + k), OBS, goal, state)


def test_numeric_fields_can_be_traced():
    sub = towards(0.2 * MAX_SPEED)
    noises = jnp.array([0.05, 0.1])

    def residual_std(noise, key):
        user = users.make_user(config("noisy").replace(noise=noise), sub)
        actions, _ = rollout(user, key, 100, 100)
        return jnp.std(actions.reshape(-1, 2) - sub(OBS, OBS.goal_pos[1]))

    stds = jax.jit(jax.vmap(residual_std))(noises, jax.random.split(jax.random.key(15), 2))
    np.testing.assert_allclose(stds, noises * MAX_SPEED, rtol=0.03)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"mode": "sleepy"}, "mode.*sleepy"),
        ({"noise": -0.5}, "noise.*-0.5"),
        ({"bias": -0.01}, "bias.*-0.01"),
        ({"max_speed": 0.0}, "max_speed.*0.0"),
        ({"speed_scale": -1.0}, "speed_scale.*-1.0"),
        ({"lag_prob": 1.5}, "lag_prob.*1.5"),
        ({"p_stop": -0.1}, "p_stop.*-0.1"),
        ({"p_resume": 2.0}, "p_resume.*2.0"),
    ],
)
def test_config_validation_names_the_bad_value(kwargs, message):
    with pytest.raises(ValueError, match=message):
        users.UserConfig(**kwargs)
    with pytest.raises(ValueError, match=message):
        users.default_config().replace(**kwargs)


def test_keep_speed_noise_turns_the_direction_only():
    # Sub-policy of speed 0.6 v_max along +x; noise 0.3: the command keeps speed 0.6 v_max and
    # its perpendicular component has std ~ 0.3 v_max * 0.6/|a + n| ~ 0.3 v_max (small angles).
    speed = 0.6 * MAX_SPEED
    user = users.make_user(config("noisy", noise=0.1).replace(keep_speed=True),
                           lambda obs, goal: jnp.array([speed, 0.0]))
    obs = Obs(gripper_pos=jnp.zeros(2), goal_pos=jnp.ones((3, 2)), obstacle_pos=jnp.zeros(2))
    state = user.init(jax.random.key(0), obs, 0)
    keys = jax.random.split(jax.random.key(1), 20000)
    actions = jax.vmap(lambda k: user.act(k, obs, 0, state)[0])(keys)
    np.testing.assert_allclose(np.linalg.norm(actions, axis=-1), speed, rtol=1e-5)
    angle = np.arctan2(actions[:, 1], actions[:, 0])
    # tan(angle) = n_y / (speed + n_x) ~ n_y / speed: std(angle) ~ 0.1 v_max / (0.6 v_max).
    assert abs(np.std(angle) - 0.1 / 0.6) < 0.01
