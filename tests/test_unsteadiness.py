"""The user's unsteadiness u_t (`arbjax.task.state`, `--unsteadiness-memory`) and the "steady"
pretraining target that reads it (`arbjax.task.authority`): golden values, parity of the
environment's running value with a recomputation from its own a^H, the same value in the
human-in-the-loop step, and the pretraining that imitates the target."""

import held_out
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arbjax import env as env_lib
from arbjax import subpolicy
from arbjax.errors import UsageError
from arbjax.run.program import PRESETS
from arbjax.task import arbitration, authority, learning
from arbjax.task import state as s_t
from arbjax.teleop import core

G = 3
MEMORY = 0.9


def test_the_update_golden_values_and_the_layout():
    u = s_t.next_unsteadiness(jnp.float32(0.2), jnp.asarray([1.0, 0.0]), jnp.asarray([0.0, 1.0]), 0.9)
    np.testing.assert_allclose(u, 0.9 * 0.2 + 0.1 * np.sqrt(2.0), rtol=1e-6)
    # A command equal to the last one (a stale command, a stop) leaves u as it is.
    same = jnp.asarray([0.3, -0.4])
    assert float(s_t.next_unsteadiness(jnp.float32(0.7), same, same, 0.9)) == pytest.approx(0.7)
    assert float(s_t.next_unsteadiness(jnp.float32(0.7), jnp.zeros(2), jnp.zeros(2), 0.9)) == pytest.approx(0.7)
    # s_t with the entry: one more, last, read back by unpack; without it the paper's 17.
    config = env_lib.default_config()
    obs = env_lib.BaxterReach(config).reset(jax.random.PRNGKey(0)).obs
    sub, b = jnp.ones((G, 2)) / 2, jnp.asarray([0.2, 0.5, 0.3])
    with_u = s_t.pack(same, sub, b, obs, config, jnp.float32(0.25))
    without = s_t.pack(same, sub, b, obs, config)
    assert with_u.shape == (s_t.size(G, memory=True),) == (18,) and without.shape == (s_t.size(G),) == (17,)
    np.testing.assert_array_equal(with_u[:17], without)
    assert float(s_t.unpack(with_u, G).unsteadiness[0]) == 0.25 and s_t.unpack(without, G).unsteadiness.shape == (0,)
    with pytest.raises(ValueError, match="s_t of length 16: 17 or 18 for 3 goals"):
        s_t.unpack(with_u[:16], G)


def _at(deg):
    r = jnp.deg2rad(jnp.asarray(deg))
    return jnp.stack([jnp.cos(r), jnp.sin(r)], -1)


def test_the_steady_target():
    b = jnp.asarray([0.5, 0.3, 0.2])
    alpha = float(authority.blend_weight(b))
    agree, disagree = _at([0.0, 5.0, 10.0]), _at([0.0, 45.0, 90.0])

    def w(sub, u, scale=0.4):
        return float(authority.target_authority(sub, b, "steady", 30.0, jnp.float32(u), scale))

    # Where the sub-policies agree the robot leads, steady user or not.
    assert w(agree, 0.0) == pytest.approx(1.0) and w(agree, 1.5) == pytest.approx(1.0)
    # Elsewhere: full authority for a steady user, alpha^2 from the scale on, linear in sigma between.
    assert w(disagree, 0.0) == pytest.approx(1.0)
    assert w(disagree, 0.4) == pytest.approx(alpha ** 2, rel=1e-5) and w(disagree, 1.2) == pytest.approx(alpha ** 2)
    assert w(disagree, 0.2) == pytest.approx(0.5 + 0.5 * alpha ** 2, rel=1e-5)
    with pytest.raises(ValueError, match="unsteadiness"):
        authority.target_authority(disagree, b, "steady", 30.0)
    # The options: the target needs the entry, the memory lies in [0, 1).
    with pytest.raises(UsageError, match="--pretrain-target='steady'.*--unsteadiness-memory"):
        PRESETS["paper"].replace(pretrain_target="steady").validate()
    for bad in (1.0, -0.1, "0.9"):
        with pytest.raises(UsageError, match="--unsteadiness-memory="):
            PRESETS["paper"].replace(unsteadiness_memory=bad).validate()
    with pytest.raises(UsageError, match="--steady-scale=0"):
        PRESETS["paper"].replace(steady_scale=0).validate()
    assert PRESETS["paper"].unsteadiness_memory == 0.0  # the reproduction's s_t is the paper's


@pytest.fixture(scope="module")
def policy_env():
    env = env_lib.BaxterReach()
    return env, subpolicy.load(None, env.config)


def _direct_rollout(arb, user, key, steps):
    reset = jax.jit(arb.reset_with_user)
    step = jax.jit(lambda s: arb.step(s, s.user_action))
    s, out = reset(key, user), []
    for _ in range(steps):
        out.append(s)
        s = step(s)
    return out


def test_the_environment_keeps_it_as_recomputed_from_its_own_commands(policy_env):
    env, policy = policy_env
    arb = arbitration.ArbitrationEnv(env, policy, user_names=("noisy_1.0", "biased", "laggy"),
                                     unsteadiness_memory=MEMORY)
    assert arb.observation_size == 18 and arbitration.ArbitrationEnv(env, policy).observation_size == 17
    final = {}
    for user in range(3):
        states = _direct_rollout(arb, user, jax.random.PRNGKey(user), 40)
        a_h = np.asarray([s.user_action for s in states], np.float64)
        u = [0.0]
        for t in range(1, len(a_h)):
            fresh = np.any(a_h[t] != a_h[t - 1])
            u.append(MEMORY * u[-1] + (1 - MEMORY) * np.linalg.norm(a_h[t] - a_h[t - 1]) if fresh else u[-1])
        got = np.asarray([s.obs[-1] for s in states])
        np.testing.assert_allclose(got, u, atol=1e-5)
        np.testing.assert_array_equal(got, np.asarray([s.unsteadiness for s in states]))
        final[arb.user_names[user]] = got[-1]
    # What the "steady" target rests on: the noisy user's command jumps, the biased user's does not.
    assert final["noisy_1.0"] > 0.5 > 0.1 > final["biased"], final


def test_the_human_in_the_loop_step_keeps_the_same_value(policy_env):
    env, policy = policy_env
    rule = authority.Rule("steady", 15.0, 0.25, 0.3)
    arb = arbitration.ArbitrationEnv(env, policy, user_names=("noisy_1.0",), actor_input="scores",
                                     actor_output="residual", unsteadiness_memory=MEMORY, rule=rule)
    actor = arb.actor()
    params = actor.init(jax.random.PRNGKey(1), jnp.zeros(arb.observation_size))
    pair = jax.tree.map(lambda x: jnp.stack([x, x]), params)
    task = core.make(arb)
    key = jax.random.PRNGKey(5)
    s = jax.jit(arb.reset_with_user)(key, 0)
    env_step = jax.jit(lambda s: arb.step(s, actor.apply(params, s.obs)))
    tele_step = jax.jit(task.step)
    ts = jax.jit(task.reset)(jax.random.split(jax.random.split(key, 4)[0])[0], s.base.info["true_goal"])
    for _ in range(25):
        s2 = env_step(s)
        ts, rec = tele_step(pair, ts, s.user_action, jnp.int32(0))
        np.testing.assert_allclose(ts.unsteadiness, s.unsteadiness, atol=1e-6)
        np.testing.assert_allclose(rec["executed_action"], s2.info["extras"]["executed_action"], atol=2e-5)
        np.testing.assert_allclose(ts.base.obs.gripper_pos, s2.base.obs.gripper_pos, atol=2e-5)
        s = s2
    assert float(s.unsteadiness) > 0.3


@pytest.mark.slow
def test_pretraining_toward_the_steady_target_reproduces_it(policy_env):
    env, policy = policy_env
    arb = arbitration.ArbitrationEnv(env, policy, actor_input="scores", actor_output="authority",
                                     unsteadiness_memory=MEMORY)
    config = learning.PretrainConfig(episodes=8, head_steps=400, actor_steps=800, target="steady", lead_angle=15.0)
    # The pretraining's data (8 episodes) and 4 held-out ones from one rollout, in its program.
    keys = held_out.episode_keys(jax.random.PRNGKey(0), config.episodes, jax.random.PRNGKey(3), 4)
    fit = config.episodes * env.config.episode_length

    def run(key):
        states = learning.collect_states_from(arb, keys, config.robot_share)
        return learning.pretrain(arb, key, config, states=states[:fit])[0], states[fit:]

    actor_params, states = jax.jit(run)(jax.random.PRNGKey(0))
    parts = s_t.unpack(states, G)
    want = authority.target_authority(parts.sub_actions, parts.scores, "steady", 15.0, parts.unsteadiness[:, 0])
    got = arb.actor().apply(actor_params, states, authority=True)
    err = float(jnp.mean(jnp.abs(got - want)))
    constant = float(jnp.mean(jnp.abs(want - jnp.median(want))))  # the best constant authority's error
    # Measured (2-core CPU, jax 0.10.2): 0.115, against 0.263 for the best constant.
    assert err < 0.12 and err < 0.5 * constant, (err, constant)
    with pytest.raises(ValueError, match="unsteadiness_memory > 0"):
        learning.pretrain(arbitration.ArbitrationEnv(env, policy, actor_output="authority"), jax.random.PRNGKey(0),
                          learning.PretrainConfig(target="steady"))


def _saturated(params, bias):
    """`params` with the last layer's output pinned at `bias`: its kernel zeroed."""
    last = {"kernel": jnp.zeros_like(params["params"]["Dense_3"]["kernel"]),
            "bias": jnp.full_like(params["params"]["Dense_3"]["bias"], bias)}
    return {"params": {**params["params"], "Dense_3": last}}


def test_the_residual_actor_is_its_rule_at_zero_and_stays_within_its_bound():
    rule = authority.Rule("steady", 15.0, 0.25, 0.2)
    actor = arbitration.make_actor("scores", G, actor_output="residual", memory=True, rule=rule)
    rng = np.random.default_rng(0)
    sub = jnp.asarray(rng.normal(size=(64, G, 2)), jnp.float32)
    b = jnp.asarray(rng.dirichlet(np.ones(G), 64), jnp.float32)
    u = jnp.asarray(rng.uniform(0, 0.6, 64), jnp.float32)
    a_h = jnp.asarray(rng.normal(size=(64, 2)), jnp.float32)
    s = jnp.concatenate([a_h, sub.reshape(64, -1), b, jnp.zeros((64, 2 + G + 1)), u[:, None]], -1)
    params = actor.init(jax.random.PRNGKey(0), s[0])
    base = authority.target_authority(sub, b, "steady", 15.0, u, 0.25)
    np.testing.assert_allclose(actor.apply(_saturated(params, 0.0), s, authority=True), base, atol=1e-6)
    np.testing.assert_allclose(actor.apply(_saturated(params, 1e3), s, authority=True), np.minimum(base + 0.2, 1.0),
                               atol=1e-6)
    np.testing.assert_allclose(actor.apply(_saturated(params, -1e3), s, authority=True),
                               np.maximum(base - 0.2, 0.0), atol=1e-6)
    # Any parameters: within the bound of the rule, and a^S on the segment [a^H, a^R_pred].
    for seed in range(3):
        p = actor.init(jax.random.PRNGKey(seed + 1), s[0])
        p = jax.tree.map(lambda x: 5.0 * x, p)
        w = actor.apply(p, s, authority=True)
        assert float(jnp.max(jnp.abs(w - base))) <= 0.2 + 1e-6 and float(jnp.min(w)) >= 0 and float(jnp.max(w)) <= 1
        np.testing.assert_allclose(actor.apply(p, s), authority.authority_action(w[:, None], a_h, sub, b), atol=1e-5)
    # The cached features (the replay buffer's) give the same action.
    feats = arbitration.head_features(params, s, actor.scores, actor.decision, actor.state, actor.mix, actor.memory)
    np.testing.assert_allclose(actor.apply(params, None, features=feats), actor.apply(params, s), atol=1e-6)
    with pytest.raises(ValueError, match="needs memory"):
        arbitration.make_actor("scores", G, actor_output="residual", rule=rule)
    config = PRESETS["paper"].replace(actor_output="residual", pretrain_target="lead", residual_bound=0.3)
    assert config.validate().rule() == authority.Rule("lead", 30.0, 0.35, 0.3) and PRESETS["paper"].rule() is None
    with pytest.raises(UsageError, match="--residual-bound=1.5"):
        config.replace(residual_bound=1.5).validate()
