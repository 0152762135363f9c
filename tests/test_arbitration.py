"""The arbitration task: s_t, Algorithm 2's reward, hindsight relabelling, pretraining, frozen head."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arbjax import ddpg, subpolicy, vonmises
from arbjax import env as env_lib
from arbjax.run.program import TASK_DDPG
from arbjax.task import arbitration, learning


@pytest.fixture(scope="module")
def arb_env():
    env = env_lib.BaxterReach()
    return arbitration.ArbitrationEnv(env, subpolicy.load(None, env.config))


@pytest.mark.slow
def test_state_is_17_dimensional_for_three_goals_and_grows_with_goals(arb_env):
    state = jax.jit(arb_env.reset)(jax.random.PRNGKey(0))
    chex.assert_shape(state.obs, (17,))
    assert arb_env.observation_size == 17
    # 2 (a^H) + 2G (a^R) + G (b) + 2 (gripper) + G (goal distances) + 1 (obstacle) for G = 4: 21.
    obs = env_lib.Observation(
        gripper_pos=jnp.zeros(2), gripper_vel=jnp.zeros(2), rot=jnp.array([1.0, 0.0]),
        obstacle_pos=jnp.zeros(2), obstacle_radius=jnp.float32(0.04), goal_pos=jnp.zeros((4, 2)),
        goal_dist=jnp.ones(4), obstacle_dist=jnp.float32(0.1), arm_clearance=jnp.float32(0.1))
    vec = arbitration.state_vector(jnp.zeros(2), jnp.zeros((4, 2)), jnp.full(4, 0.25), obs, env_lib.default_config())
    chex.assert_shape(vec, (21,))
    # The scores sit right after the user and sub-policy actions.
    np.testing.assert_allclose(vec[10:14], 0.25)


def test_agreement_reward_golden_values():
    a_h = jnp.array([1.0, 0.0])
    a_s = jnp.array([0.6, 0.8])
    sub = jnp.array([[0.0, 1.0], [1.0, 0.0], [0.0, -1.0]])
    scores = jnp.array([0.5, 0.3, 0.2])
    # Multimodal: R_agree = -|a^H - a^S|^2 = -(0.4^2 + 0.8^2) = -0.8; R_speed = -|1 - 1| = 0.
    r = arbitration.agreement_reward(a_h, sub, scores, a_s, 0, True)
    assert float(r) == pytest.approx(-0.8, abs=1e-6)
    # Unimodal, true goal 0: R_agree = -|a^R_0 - a^S|^2 = -(0.6^2 + 0.2^2) = -0.4.
    r = arbitration.agreement_reward(a_h, sub, scores, a_s, 0, False)
    assert float(r) == pytest.approx(-0.4, abs=1e-6)
    # Unimodal, true goal 1: -(0.4^2 + 0.8^2) = -0.8.
    r = arbitration.agreement_reward(a_h, sub, scores, a_s, 1, False)
    assert float(r) == pytest.approx(-0.8, abs=1e-6)
    # Speed term: a^H at half speed, a^S = a^H at full speed, multimodal:
    # R_agree = -|(0.5, 0) - (1, 0)|^2 = -0.25; R_speed = -|0.5 - 1| = -0.5; total -0.75.
    r = arbitration.agreement_reward(jnp.array([0.5, 0.0]), sub, scores, jnp.array([1.0, 0.0]), 0, True)
    assert float(r) == pytest.approx(-0.75, abs=1e-6)


def _episode(true_goal, scores, sub, a_s, a_h, env_reward):
    t = scores.shape[0]
    extras = {"user_action": a_h, "sub_actions": sub, "scores": scores, "executed_action": a_s,
              "true_goal": jnp.full((t,), true_goal, jnp.int32), "user_index": jnp.zeros((t,), jnp.int32)}
    zeros = jnp.zeros((t,))
    return ddpg.Transition(obs=jnp.zeros((t, 17)), action=a_s, reward=env_reward, next_obs=jnp.zeros((t, 17)),
                           terminated=zeros, truncated=zeros, valid=jnp.ones((t,)), extras=extras)


@pytest.mark.slow
def test_relabel_uses_the_true_goal_not_the_predicted_one():
    # One step, unimodal (score 0.97 on goal 0 dominates), but the true goal is 1: the reward
    # must pull a^S toward a^R_1 = (0, 1), so a^S = (0, 1) gets R_agree = 0, and with
    # |a^H| = |a^S| = 1 also R_speed = 0: r = R_env = 3.
    sub = jnp.array([[[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]])
    scores = jnp.array([[0.97, 0.02, 0.01]])
    cfg = vonmises.default_config()
    assert not bool(vonmises.is_decision_point(sub[0], scores[0], cfg))
    ep = _episode(1, scores, sub, jnp.array([[0.0, 1.0]]), jnp.array([[0.0, -1.0]]), jnp.array([3.0]))
    r = arbitration.make_relabel(cfg, jnp.int32(0))(ep, None)
    np.testing.assert_allclose(r, [3.0], atol=1e-6)
    # Had the predicted goal (0) been used, R_agree would be -|(1,0) - (0,1)|^2 = -2.
    ep0 = _episode(0, scores, sub, jnp.array([[0.0, 1.0]]), jnp.array([[0.0, -1.0]]), jnp.array([3.0]))
    np.testing.assert_allclose(arbitration.make_relabel(cfg, jnp.int32(0))(ep0, None), [1.0], atol=1e-6)


def test_relabel_follows_the_human_at_decision_points_and_the_env_variant():
    # Two opposite sub-policies with equal scores: multimodal, so R_agree = -|a^H - a^S|^2.
    sub = jnp.array([[[0.0, 1.0], [0.0, -1.0], [0.0, 1.0]]])
    scores = jnp.array([[0.45, 0.45, 0.10]])
    cfg = vonmises.default_config()
    assert bool(vonmises.is_decision_point(sub[0], scores[0], cfg))
    a_h, a_s = jnp.array([[1.0, 0.0]]), jnp.array([[0.0, 0.0]])
    ep = _episode(0, scores, sub, a_s, a_h, jnp.array([-10.0]))
    # -|(1, 0)|^2 - |1 - 0| + R_env = -1 - 1 - 10.
    np.testing.assert_allclose(arbitration.make_relabel(cfg, jnp.int32(0))(ep, None), [-12.0], atol=1e-6)
    # The environment-reward variant keeps R_env only.
    np.testing.assert_allclose(arbitration.make_relabel(cfg, jnp.int32(1))(ep, None), [-10.0], atol=1e-6)


def test_speed_reward_weight_reaches_the_tasks_reward(env, policy):
    """--speed-reward-weight c: r = R_agree + c R_speed + R_env, in the task's relabel and in its
    per-step reward alike; the paper's c = 1 by default; a negative c is refused by its flag."""
    from arbjax import train
    from arbjax.errors import UsageError
    from arbjax.run import program

    sub = jnp.array([[[0.0, 1.0], [0.0, -1.0], [0.0, 1.0]]])
    scores = jnp.array([[0.45, 0.45, 0.10]])
    a_h, a_s = jnp.array([[1.0, 0.0]]), jnp.array([[0.0, 0.0]])
    ep = _episode(0, scores, sub, a_s, a_h, jnp.array([-10.0]))  # a decision point: R_agree -1, R_speed -1
    # A state to step from (reset does not read c): one compiled reset, not an eager one per c.
    state = jax.jit(program.make_task(train.parse_args([])[0], env, policy, arbitration.TRAIN_USERS).reset)(
        jax.random.PRNGKey(0))
    for flags, expected in (([], -12.0), (["--speed-reward-weight", "0"], -11.0),
                            (["--speed-reward-weight", "2.5"], -13.5)):
        config, _ = train.parse_args(flags)
        task = program.make_task(config, env, policy, arbitration.TRAIN_USERS)
        np.testing.assert_allclose(task.relabel(jnp.int32(0))(ep, None), [expected], atol=1e-6)
        np.testing.assert_allclose(task.relabel(jnp.int32(1))(ep, None), [-10.0], atol=1e-6)
        row = {k: v[0] for k, v in ep.extras.items()}
        stepped = state.replace(reward=jnp.float32(-10.0), info={**state.info, "extras": row})
        assert float(task.step_reward(stepped, 1.0)[0]) == pytest.approx(expected, abs=1e-5)
    with pytest.raises(UsageError, match=r"^--speed-reward-weight=-1.0: must be a finite number"):
        train.parse_args(["--speed-reward-weight", "-1"])[0].validate()


@pytest.mark.slow
def test_step_records_what_algorithm_2_needs(arb_env):
    state = jax.jit(arb_env.reset)(jax.random.PRNGKey(1))
    nxt = jax.jit(arb_env.step)(state, jnp.array([0.5, 0.0]))
    ex = nxt.info["extras"]
    np.testing.assert_allclose(ex["user_action"], state.user_action)
    np.testing.assert_allclose(ex["sub_actions"], state.sub_actions)
    np.testing.assert_allclose(ex["scores"], state.scores)
    np.testing.assert_allclose(ex["executed_action"], [0.5, 0.0])
    assert int(ex["true_goal"]) == int(state.base.info["true_goal"])
    chex.assert_tree_all_finite(nxt.obs)


def _dots_on(jaxpr, shape):
    """dot_generals in a jaxpr and its sub-jaxprs (branches, loops) with an operand of `shape`."""
    n = 0
    for eqn in jaxpr.eqns:
        n += eqn.primitive.name == "dot_general" and any(
            getattr(v.aval, "shape", None) == shape for v in eqn.invars)
        for sub in jax.core.jaxprs_in_params(eqn.params):
            n += _dots_on(sub, shape)
    return n


@pytest.mark.slow
def test_user_query_joins_the_goals_sub_policy_pass(arb_env):
    """Each user's action in the env equals the standalone user's (`users.make_user(...).act`,
    which runs the sub-policy itself), while the env's step runs the network once, batched over
    the goals and the user's query: its first layer appears once in the step's program, not once
    more per user that queries the sub-policy (noisy, biased)."""
    from arbjax.task import users

    base = jax.jit(arb_env.env.reset)(jax.random.PRNGKey(5))
    keys = jax.random.split(jax.random.PRNGKey(6), 3)
    action = jnp.array([0.3, 0.2])
    reset_from, step = jax.jit(arb_env.reset_from), jax.jit(arb_env.step)  # the user index is traced
    for index, name in enumerate(arb_env.user_names):
        prev = reset_from(base, index, *keys)
        nxt = step(prev, action)
        key_act, _ = jax.random.split(prev.key)  # as ArbitrationEnv.step splits its key
        alone = users.make_user(arbitration.user_config(name, arb_env.max_speed), arb_env.subpolicy)
        expected, _ = jax.jit(alone.act)(key_act, nxt.base.obs, nxt.base.info["true_goal"], prev.user_state)
        np.testing.assert_allclose(nxt.user_action * arb_env.max_speed, expected, atol=1e-6, err_msg=name)
    first_layer = (arb_env.subpolicy.config.num_features, arb_env.subpolicy.config.hidden[0])
    step = jax.make_jaxpr(arb_env.step)(prev, action)
    assert _dots_on(step.jaxpr, first_layer) == 1


@pytest.fixture(scope="module")
def short_training(arb_env):
    """A trainer with a short pretraining (8 episodes, 600 steps a stage), its initial state and
    the state and metrics after 3 episodes (1 warm-up, 2 with updates): compiled and run once for
    the pretraining, frozen-head and cached-feature tests."""
    cfg = TASK_DDPG.replace(episode_length=arb_env.env.config.episode_length,
        num_episodes=3, warmup_episodes=1, actor_delay_episodes=0, batch_size=32, buffer_size=2000)
    trainer = learning.make_trainer(arb_env, cfg, learning.PretrainConfig(episodes=8, head_steps=600,
                                                                               actor_steps=600))
    ts = jax.jit(trainer.init)(jax.random.PRNGKey(2), jnp.int32(0))
    ts2, metrics = jax.jit(lambda s: trainer.run_episodes(s, jnp.int32(0), 3))(ts)
    return cfg, ts, ts2, metrics


@pytest.mark.slow
def test_pretraining_gives_full_robot_authority_and_training_keeps_the_head_frozen(arb_env, short_training):
    _, ts, ts2, metrics = short_training
    actor_params, critic_params = ts.actor_params, ts.critic_params  # as Trainer.init pretrained them
    states = jax.jit(lambda k: learning.collect_states(arb_env, k, 4, 0.5))(jax.random.PRNGKey(3))
    target = arbitration.predicted_action(states, 3)
    pred = arbitration.Actor().apply(actor_params, states)
    mse = float(jnp.mean(jnp.sum((pred - target) ** 2, -1)))
    # An untrained actor (actions near 0) is off by the targets' mean square, 0.60 here; this short
    # pretraining, from Trainer.init's key, gets to 0.08. The sub-policies point up to
    # 60+ degrees apart, so the head must pick one by the scores, which flip near a tie.
    untrained = float(jnp.mean(jnp.sum(target**2, -1)))
    assert mse < 0.4 * untrained, (mse, untrained)
    chex.assert_trees_all_equal(actor_params["params"]["head"], critic_params["params"]["head"])

    assert int(ts2.num_updates) > 0
    chex.assert_trees_all_equal(ts2.actor_params["params"]["head"], ts.actor_params["params"]["head"])
    chex.assert_trees_all_equal(ts2.critic_params["params"]["head"], ts.critic_params["params"]["head"])
    # The rest of the actor did learn.
    moved = jax.tree_util.tree_map(lambda a, b: float(jnp.max(jnp.abs(a - b))),
                                   ts2.actor_params["params"]["Dense_0"], ts.actor_params["params"]["Dense_0"])
    assert max(jax.tree_util.tree_leaves(moved)) > 0
    chex.assert_tree_all_finite(metrics)


@pytest.mark.slow
def test_cached_head_features_give_the_update_of_the_full_networks(arb_env, short_training):
    """The replay buffer's cached head features (ddpg.FrozenFeatures) change nothing: one update
    from them equals the update that runs the heads on the stored states, and the stored
    features are the heads' outputs."""
    cfg, _, state, _ = short_training
    size = int(state.buffer.size)
    assert size > 0 and int(state.num_updates) > 0
    # The frozen heads' targets are the heads, exactly (what the cached features assume).
    for online, target in ((state.actor_params, state.target_actor_params),
                           (state.critic_params, state.target_critic_params)):
        chex.assert_trees_all_equal(target["params"]["head"], online["params"]["head"])
    data = jax.tree.map(lambda x: x[:size], state.buffer.data)
    for params, which in ((state.actor_params, 0), (state.critic_params, 1)):
        np.testing.assert_allclose(data.features[which], arbitration.head_features(params, data.obs), atol=1e-6)
        np.testing.assert_allclose(data.next_features[which], arbitration.head_features(params, data.next_obs),
                                   atol=1e-6)
    networks = arbitration.make_networks(cfg, arb_env.observation_size)
    batch = ddpg.replay_buffer_sample(state.buffer, jax.random.PRNGKey(5), cfg.batch_size)
    cached, cached_metrics = jax.jit(ddpg.make_update(cfg, networks))(state, batch)
    full, full_metrics = jax.jit(ddpg.make_update(cfg, networks.replace(features=None)))(state, batch)
    chex.assert_trees_all_close(cached_metrics, full_metrics, rtol=1e-5)
    chex.assert_trees_all_close(cached.learner(), full.learner(), rtol=1e-5, atol=1e-7)
    # And the update did something.
    assert float(jnp.max(jnp.abs(cached.critic_params["params"]["Dense_0"]["kernel"]
                                 - state.critic_params["params"]["Dense_0"]["kernel"]))) > 0


@pytest.mark.parametrize("actor_input, width", [("paper", 4), ("scores", 7), ("decision", 8), ("state", 19)])
def test_each_actor_input_reads_what_it_names_and_its_cached_features_match(actor_input, width):
    g = 3
    s = jax.random.uniform(jax.random.PRNGKey(3), (5, 17), minval=-1.0, maxval=1.0)
    actor = arbitration.make_actor(actor_input, g)
    critic = arbitration.critic_for(actor)
    params = actor.init(jax.random.PRNGKey(0), s[0])
    cparams = critic.init(jax.random.PRNGKey(1), s[0], jnp.zeros(2))
    feats = arbitration.head_features(params, s, actor.scores, actor.decision, actor.state)
    assert feats.shape == (5, width)
    np.testing.assert_array_equal(feats[:, 2:4], s[:, :2])  # a^H, after the head's 2 outputs
    if actor_input == "state":
        np.testing.assert_array_equal(feats[:, 4:], s[:, 2:])  # every sub-policy, score, feature
    if actor_input in ("scores", "decision"):
        np.testing.assert_array_equal(feats[:, 4:7], s[:, 2 + 2 * g:2 + 3 * g])
    if actor_input == "decision":
        sub = s[:, 2:2 + 2 * g].reshape(5, g, 2)
        verdict = vonmises.is_decision_point(sub, s[:, 2 + 2 * g:2 + 3 * g], vonmises.default_config())
        np.testing.assert_array_equal(feats[:, -1], verdict.astype(jnp.float32))
    np.testing.assert_allclose(actor.apply(params, s), actor.apply(params, None, features=feats), atol=1e-6)
    a = jnp.zeros((5, 2))
    cfeats = arbitration.head_features(cparams, s, critic.scores, critic.decision, critic.state)
    np.testing.assert_allclose(critic.apply(cparams, s, a), critic.apply(cparams, None, a, features=cfeats), atol=1e-6)
