"""The Gymnasium adapter: per-step reward = hindsight relabel, env_checker, seeding, one compile.

The first tests need JAX only; those that build the `gymnasium.Env` need gymnasium, which the
test extras install (without it they skip).
"""

import warnings

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arbjax import ddpg
from arbjax.task import arbitration, gym_adapter


@pytest.fixture(scope="module")
def arb_env():
    return gym_adapter.default_arb_env()


@pytest.fixture(scope="module")
def gym():
    return pytest.importorskip("gymnasium")


def _rollout(arb_env, key, combined):
    """One episode with the core's step: actions half the user's, half noise; per-step rewards
    and the episode buffer DDPG would hand to `relabel` (extras of the state after each step)."""
    core = gym_adapter.make_core(arb_env)
    key_reset, key_noise = jax.random.split(key)
    state = core.reset(key_reset)
    horizon = arb_env.env.config.episode_length

    def body(carry, key):
        s, alive = carry
        action = 0.5 * s.user_action + 0.6 * jax.random.normal(key, (2,))
        nxt, reward, terms = core.step(s, action, combined)
        transition = ddpg.Transition(
            obs=s.obs, action=jnp.clip(action, -1, 1), reward=nxt.reward, next_obs=nxt.obs,
            terminated=nxt.info["terminated"], truncated=nxt.info["truncated"], valid=alive,
            extras=nxt.info["extras"])
        return (nxt, alive * (1.0 - nxt.done)), (transition, reward, terms)

    keys = jax.random.split(key_noise, horizon)
    return jax.lax.scan(body, (state, jnp.float32(1.0)), keys)[1]


@pytest.mark.slow
def test_per_step_reward_equals_hindsight_relabel(arb_env):
    with jax.debug_key_reuse(True):
        episode, reward, terms = jax.jit(_rollout, static_argnums=0)(arb_env, jax.random.PRNGKey(3), 1.0)
        _, reward_env, _ = jax.jit(_rollout, static_argnums=0)(arb_env, jax.random.PRNGKey(3), 0.0)
    valid = np.asarray(episode.valid) > 0
    # Training's relabel (one compiled program for both variants: the variant is traced).
    relabel_fn = jax.jit(lambda episode, i: arb_env.relabel(i)(episode, None))
    relabel = {v: relabel_fn(episode, jnp.int32(i)) for i, v in enumerate(arbitration.VARIANTS)}
    chex.assert_tree_all_finite((reward, relabel))
    np.testing.assert_allclose(np.asarray(reward)[valid], np.asarray(relabel["combined"])[valid], atol=1e-6)
    np.testing.assert_allclose(np.asarray(reward_env)[valid], np.asarray(relabel["env"])[valid], atol=1e-6)
    np.testing.assert_allclose(np.asarray(reward_env), np.asarray(episode.reward))
    # The episode visits both sides of the FVMM test, so both branches of R_agree were compared,
    # and the agreement terms are not trivially zero.
    decision = np.asarray(terms["decision_point"])[valid]
    assert decision.any() and (~decision).any()
    assert np.all(np.asarray(terms["r_agree_speed"])[valid] <= 0)
    assert np.abs(np.asarray(terms["r_agree_speed"])[valid]).sum() > 1.0


def test_step_reward_golden_values(arb_env):
    state = jax.jit(arb_env.reset)(jax.random.PRNGKey(0))
    a_h, a_s = jnp.array([1.0, 0.0]), jnp.array([0.6, 0.8])

    def with_step(sub, scores):
        extras = {**state.info["extras"], "user_action": a_h, "sub_actions": jnp.asarray(sub),
                  "scores": jnp.asarray(scores), "executed_action": a_s, "true_goal": jnp.int32(1)}
        return state.replace(reward=jnp.float32(10.0), info={**state.info, "extras": extras})

    # Co-directed sub-policies, one dominant score: one tall peak, unimodal, so R_agree aims at
    # a^R_{g*} = (0, 1): R_agree = -(0.6^2 + 0.2^2) = -0.4; R_speed = -|1 - 1| = 0; r = 10 - 0.4.
    agree = with_step([[0.0, 1.0]] * 3, [0.1, 0.8, 0.1])
    # Three directions 90 and 180 degrees apart, equal scores: no significant peak, multimodal,
    # so R_agree aims at a^H = (1, 0): -(0.4^2 + 0.8^2) = -0.8; r = 10 - 0.8.
    decide = with_step([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]], [1 / 3, 1 / 3, 1 / 3])
    step_reward = jax.jit(arb_env.step_reward)  # one program: the variant weight is traced
    for nxt, multimodal, expected in ((agree, False, 9.6), (decide, True, 9.2)):
        reward, terms = step_reward(nxt, 1.0)
        assert bool(terms["decision_point"]) is multimodal
        assert float(reward) == pytest.approx(expected, abs=1e-5)
        # The env variant pays R_env alone.
        assert float(step_reward(nxt, 0.0)[0]) == pytest.approx(10.0)


def test_seed_keys_use_every_bit_of_the_seed():
    # jax.random.PRNGKey(2**40) and PRNGKey(0) are the same key without x64; these differ.
    keys = [np.asarray(gym_adapter.seed_key(s)) for s in (0, 1, 2**32, 2**40, 2**63 + 1)]
    assert len({k.tobytes() for k in keys}) == len(keys)
    np.testing.assert_array_equal(gym_adapter.seed_key(7), gym_adapter.seed_key(7))
    with pytest.raises(ValueError):
        gym_adapter.seed_key(-1)


def test_env_checker_passes(gym, arb_env):
    from gymnasium.utils.env_checker import check_env

    env = gym_adapter.ArbitrationGymEnv(arb_env)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test, except:
        warnings.filterwarnings("ignore", message=".*infinity")  # s_t is unbounded, honestly
        check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=0)
    chex.assert_shape(obs, (17,))
    assert obs.dtype == np.float32 and info["user"] in arbitration.TRAIN_USERS


def test_seeded_episodes_replay_in_pure_jax(gym, arb_env):
    env = gym_adapter.ArbitrationGymEnv(arb_env)
    core = gym_adapter.make_core(arb_env)
    obs, _ = env.reset(seed=11)
    state = jax.jit(core.reset)(gym_adapter.first_episode_key(11))
    np.testing.assert_array_equal(obs, np.asarray(state.obs))
    step = jax.jit(core.step)
    for t in range(5):
        action = np.array([0.3, -0.2 * t], np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        state, ref_reward, terms = step(state, action, 1.0)
        np.testing.assert_allclose(obs, np.asarray(state.obs), atol=1e-6)
        assert reward == pytest.approx(float(ref_reward), abs=1e-6)
        assert info["r_env"] + info["r_agree_speed"] == pytest.approx(reward, abs=1e-5)
        assert not truncated
    # The env variant pays R_env alone.
    env_only = gym_adapter.ArbitrationGymEnv(arb_env, variant="env")
    env_only.reset(seed=11)
    _, reward, *_, info = env_only.step(np.zeros(2, np.float32))
    assert reward == info["r_env"]


def test_compiles_once_for_every_adapter_of_an_env(gym, arb_env):
    envs = [gym_adapter.ArbitrationGymEnv(arb_env, variant=v) for v in arbitration.VARIANTS]
    for i, env in enumerate(envs):
        env.reset(seed=i)
        for _ in range(3):
            env.step(env.action_space.sample())
            env.step([0.1, 0.2])  # a list of Python floats: converted, not retraced
        env.reset()
    fns = gym_adapter.compiled_core(arb_env)
    assert fns.step._cache_size() == 1 and fns.reset._cache_size() == 1


def test_truncates_at_the_time_limit_and_registers(gym, arb_env):
    gym_adapter.register()
    env = gym.make(gym_adapter.ENV_ID)
    env.reset(seed=0)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        _, _, terminated, truncated, info = env.step(np.zeros(2, np.float32))  # hold still
        steps += 1
    assert truncated and not terminated and not info["is_success"]
    assert steps == arb_env.env.config.episode_length
    with pytest.raises(ValueError):
        gym_adapter.ArbitrationGymEnv(arb_env, variant="sparse")
