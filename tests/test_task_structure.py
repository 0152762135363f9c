"""Tests that pin the task's structure (issue: the paper's decision points), not its outcome.

- Reaching any object ends an episode; it is a success only at the true goal.
- In the "paper" scene the robot's own paths to the left and right goals pass the obstacle on
  opposite sides, and the mixture (FVMM) is multimodal before the obstacle and between the
  goals, and unimodal near the grasp (Fig. 2); in the "tall" scene the forearm blocks the +y
  side.
- The intent scores stay ambiguous at the obstacle and are confident at the object (Fig. 2's
  levels, `arbjax.task.intent`'s temperature).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arbjax import env as env_lib
from arbjax import subpolicy, vonmises
from arbjax.task import intent

pytestmark = pytest.mark.slow  # whole training runs, planning or servers: `-m "not slow"` skips them


def _near_goal_state(env, true_goal, reached_goal):
    """A state one step short of goal `reached_goal`, heading for it, with true goal `true_goal`."""
    scene = env_lib.Scene(goal_pos=jnp.asarray([[0.65, -0.53], [0.65, -0.35], [0.65, -0.17]]),
                          obstacle_pos=jnp.asarray([0.45, -0.35]), obstacle_radius=jnp.asarray(0.04),
                          start_pos=jnp.asarray([0.60, -0.35]) + jnp.asarray([0.0, 0.18]) * (reached_goal - 1))
    return env.reset_to(scene, jnp.asarray(true_goal)), scene.goal_pos[reached_goal]


@pytest.mark.parametrize("true_goal, reached", [(1, 1), (0, 1), (2, 1)])
def test_reaching_any_object_ends_the_episode_success_only_at_the_true_goal(env, true_goal, reached):
    state, goal = _near_goal_state(env, true_goal, reached)
    step = jax.jit(env.step)
    for _ in range(10):
        state = step(state, env.config.max_speed * (goal - state.obs.gripper_pos) /
                     jnp.linalg.norm(goal - state.obs.gripper_pos))
        if state.done:
            break
    assert float(state.info["terminated"]) == 1.0
    assert float(state.metrics["goal_reached"]) == float(true_goal == reached)
    assert float(state.reward) == (env.config.reward_goal if true_goal == reached else 0.0)


def test_a_wrong_object_costs_its_reward_and_the_true_goal_still_pays():
    env = env_lib.BaxterReach(env_lib.scene_config("paper").replace(reward_wrong_goal=-7.0))
    step = jax.jit(env.step)
    for true_goal, reward in ((0, -7.0), (1, env.config.reward_goal)):
        state, goal = _near_goal_state(env, true_goal, 1)
        rewards = []
        for _ in range(10):
            state = step(state, env.config.max_speed * (goal - state.obs.gripper_pos) /
                         jnp.linalg.norm(goal - state.obs.gripper_pos))
            rewards.append(float(state.reward))
            if state.done:
                break
        assert float(state.info["terminated"]) == 1.0 and rewards[-1] == reward
        assert all(r == 0.0 for r in rewards[:-1])  # nothing on the way there
        assert float(state.metrics["reward_wrong_goal"]) == (-7.0 if true_goal == 0 else 0.0)
    with pytest.raises(ValueError, match="reward_wrong_goal=nan"):
        env_lib.scene_config("paper").replace(reward_wrong_goal=float("nan")).validate()


def test_the_earlier_rule_ends_only_at_the_true_goal():
    env = env_lib.BaxterReach(env_lib.scene_config("tall", "true_goal"))
    state, goal = _near_goal_state(env, 0, 1)
    step = jax.jit(env.step)
    for _ in range(6):
        state = step(state, env.config.max_speed * (goal - state.obs.gripper_pos) /
                     jnp.linalg.norm(goal - state.obs.gripper_pos) * 0.3)
    assert float(state.metrics["any_goal_reached"]) == 1.0
    assert float(state.info["terminated"]) == 0.0


@functools.lru_cache(maxsize=1)
def _all_robot_paths(episodes: int = 64):
    """Robot-only rollouts (the goal's own sub-policy drives) from the env's resets with the
    obstacle in the middle of its range, for each of the three goals (one compiled program,
    the goal traced): positions, sub-policy actions, scores, alive and distance per step."""
    env = env_lib.BaxterReach()
    policy = subpolicy.load(None, env.config)
    c = env.config
    cfg = intent.IntentConfig(max_speed=c.max_speed, dt=c.dt)

    def episode(goal, key):
        scene = env.sample_scene(key)
        scene = scene.replace(obstacle_pos=jnp.asarray([np.mean(c.obstacle_x_range), np.mean(c.obstacle_y_range)]))
        state = env.reset_to(scene, goal)
        filt = intent.init(scene.goal_pos, state.obs.gripper_pos, cfg)

        def body(carry, _):
            s, f = carry
            sub = policy.all_goals(s.obs)
            b = intent.scores(f, cfg)
            nxt = env_lib.hold_when_done(s, env.step(s, sub[goal]))
            return (nxt, intent.update(f, nxt.obs.gripper_pos, cfg)), (
                s.obs.gripper_pos, sub, b, 1.0 - s.done, s.obs.goal_dist[goal])

        (final, _), trace = jax.lax.scan(body, (state, filt), None, length=c.episode_length)
        return trace, final.metrics["goal_reached"], scene

    keys = jnp.stack([jax.random.split(jax.random.PRNGKey(g), episodes) for g in range(3)])
    run = jax.jit(jax.vmap(jax.vmap(episode, in_axes=(None, 0)), in_axes=(0, 0)))
    return jax.tree_util.tree_map(np.asarray, run(jnp.arange(3), keys))


def _robot_paths(goal: int):
    return jax.tree_util.tree_map(lambda x: x[goal], _all_robot_paths())


def _side_at_obstacle(goal):
    (pos, _, _, alive, _), success, scene = _robot_paths(goal)
    sides = []
    for e in range(pos.shape[0]):
        p = pos[e][alive[e] > 0]
        i = np.argmin(np.abs(p[:, 0] - scene.obstacle_pos[e, 0]))
        sides.append(np.sign(p[i, 1] - scene.obstacle_pos[e, 1]))
    return np.asarray(sides), success


def test_left_and_right_goals_pass_the_obstacle_on_opposite_sides():
    # Goal 0 is at -y (right of the arm's base), goal 2 at +y.
    left, ok_left = _side_at_obstacle(0)
    right, ok_right = _side_at_obstacle(2)
    assert ok_left.mean() > 0.9 and ok_right.mean() > 0.9
    assert (left < 0).mean() > 0.8, f"goal 0 passes on -y in {(left < 0).mean():.0%} of paths"
    assert (right > 0).mean() > 0.8, f"goal 2 passes on +y in {(right > 0).mean():.0%} of paths"


def _verdicts(goal):
    (pos, sub, scores, alive, dist), _, scene = _robot_paths(goal)
    multi = np.asarray(vonmises.is_decision_point(jnp.asarray(sub), jnp.asarray(scores), vonmises.default_config()))
    return pos, multi, scores, alive > 0, dist, scene


def test_fvmm_multimodal_before_the_obstacle_and_between_goals_unimodal_at_the_grasp():
    pos, multi, _, alive, dist, scene = _verdicts(1)  # the middle goal: both decisions arise
    before = alive & (pos[..., 0] < scene.obstacle_pos[:, None, 0] - 0.06)
    between = alive & (pos[..., 0] > scene.obstacle_pos[:, None, 0] + 0.06) & (dist > 0.08)
    grasp = alive & (dist < 0.05)
    assert multi[before].mean() > 0.3, f"multimodal in {multi[before].mean():.0%} of steps before the obstacle"
    assert np.mean([multi[e][between[e]].any() for e in range(len(multi))]) > 0.5
    assert multi[grasp].mean() < 0.1, f"multimodal in {multi[grasp].mean():.0%} of steps near the grasp"


def test_scores_ambiguous_approaching_the_obstacle_confident_at_the_object():
    """Fig. 2: the top score about even approaching the obstacle (Fig. 2e: 0.524; here 10 cm
    before its centre, about 5 cm before its edge), above 0.85 at the object; on the robot's own
    paths to each goal (measured medians 0.55-0.61 and 0.91-0.99)."""
    for goal in range(3):
        pos, _, scores, alive, dist, scene = _verdicts(goal)
        at_obstacle, at_object = [], []
        for e in range(len(pos)):
            idx = np.nonzero(alive[e])[0]
            i = idx[np.argmin(np.abs(pos[e, idx, 0] - (scene.obstacle_pos[e, 0] - 0.10)))]
            at_obstacle.append(scores[e, i].max())
            at_object.append(scores[e, idx[-1], goal])
        assert 0.4 < np.median(at_obstacle) < 0.7, (goal, np.median(at_obstacle))
        assert np.median(at_object) > 0.85, (goal, np.median(at_object))
