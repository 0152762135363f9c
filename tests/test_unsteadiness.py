"""The user's unsteadiness u_t (`arbjax.task.state`, `--unsteadiness-memory`) and the "steady"
pretraining target that reads it (`arbjax.task.authority`): golden values, parity of the
environment's running value with a recomputation from its own a^H, the same value in the
human-in-the-loop step, and the pretraining that imitates the target."""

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
    arb = arbitration.ArbitrationEnv(env, policy, user_names=("noisy_1.0",), actor_input="scores",
                                     actor_output="authority", unsteadiness_memory=MEMORY)
    actor = arbitration.actor_for(arb)
    params = actor.init(jax.random.PRNGKey(1), jnp.zeros(arb.observation_size))
    pair = jax.tree.map(lambda x: jnp.stack([x, x]), params)
    task = core.make(env, policy, arb.intent_config, arb.vonmises_config, "scores", "authority", MEMORY)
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


def test_pretraining_toward_the_steady_target_reproduces_it(policy_env):
    env, policy = policy_env
    arb = arbitration.ArbitrationEnv(env, policy, actor_input="scores", actor_output="authority",
                                     unsteadiness_memory=MEMORY)
    config = learning.PretrainConfig(episodes=8, head_steps=400, actor_steps=800, target="steady", lead_angle=15.0)
    actor_params, _ = jax.jit(lambda k: learning.pretrain(arb, k, config))(jax.random.PRNGKey(0))
    states = jax.jit(lambda k: learning.collect_states(arb, k, 4, 0.5))(jax.random.PRNGKey(3))
    parts = s_t.unpack(states, G)
    want = authority.target_authority(parts.sub_actions, parts.scores, "steady", 15.0, parts.unsteadiness[:, 0])
    got = arbitration.actor_for(arb).apply(actor_params, states, authority=True)
    err = float(jnp.mean(jnp.abs(got - want)))
    constant = float(jnp.mean(jnp.abs(want - jnp.median(want))))  # the best constant authority's error
    # Measured (2-core CPU): 0.115, against 0.33 for the best constant.
    assert err < 0.12 and err < 0.5 * constant, (err, constant)
    with pytest.raises(ValueError, match="unsteadiness_memory > 0"):
        learning.pretrain(arbitration.ArbitrationEnv(env, policy, actor_output="authority"), jax.random.PRNGKey(0),
                          learning.PretrainConfig(target="steady"))
