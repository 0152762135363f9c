"""The authority actor and its pretraining targets (`arbjax.task.authority`, `--actor-output
authority`), hindsight optimisation (`methods.hindsight_action`), and `--preset beyond`."""

import held_out
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arbjax import env as env_lib
from arbjax import subpolicy
from arbjax.task import arbitration, authority, learning, methods

G = 3


def state(a_h, sub, scores, rest=None):
    """s_t (17,) with these a^H, a^R (G, 2) and scores; the gripper and distances `rest`."""
    rest = jnp.zeros(2 + G + 1) if rest is None else rest
    return jnp.concatenate([jnp.asarray(a_h), jnp.ravel(jnp.asarray(sub)), jnp.asarray(scores), rest])


SUB = jnp.asarray([[0.6, 0.2], [-0.3, 0.7], [0.1, -0.9]])
A_H = jnp.asarray([0.4, -0.5])


def saturated(params, bias):
    """`params` with the authority layer's output pinned at sigmoid(bias): its kernel zeroed."""
    last = dict(params["params"]["Dense_3"])
    last = {"kernel": jnp.zeros_like(last["kernel"]), "bias": jnp.full_like(last["bias"], bias)}
    return {"params": {**params["params"], "Dense_3": last}}


@pytest.mark.parametrize("actor_input", ["paper", "scores", "decision", "state"])
def test_authority_zero_is_the_human_and_one_the_prediction_exactly(actor_input):
    actor = arbitration.make_actor(actor_input, G, actor_output="authority")
    s = jnp.stack([state(A_H, SUB, b) for b in ([0.2, 0.5, 0.3], [0.7, 0.2, 0.1], [0.1, 0.1, 0.8])])
    params = actor.init(jax.random.PRNGKey(0), s[0])
    human = actor.apply(saturated(params, -1e3), s)
    robot = actor.apply(saturated(params, 1e3), s)
    np.testing.assert_array_equal(human, jnp.broadcast_to(A_H, (3, 2)))
    np.testing.assert_array_equal(robot, SUB[jnp.asarray([1, 0, 2])])
    np.testing.assert_array_equal(actor.apply(saturated(params, 1e3), s, authority=True), 1.0)
    # Any authority lies on the segment between a^H and a^R_pred, and is what it returns as w.
    w = actor.apply(params, s, authority=True)
    np.testing.assert_allclose(actor.apply(params, s), w[:, None] * robot + (1 - w[:, None]) * human, atol=1e-6)
    # The cached features (the replay buffer's) give the same action.
    feats = arbitration.head_features(params, s, actor.scores, actor.decision, actor.state, actor.mix)
    np.testing.assert_allclose(actor.apply(params, None, features=feats), actor.apply(params, s), atol=1e-6)


def test_blending_is_the_authority_alpha_and_hindsight_blends_toward_every_goal():
    for b in ([1 / 3, 1 / 3, 1 / 3], [0.7, 0.2, 0.1], [0.2, 0.3, 0.5], [1.0, 0.0, 0.0]):
        s = state(A_H, SUB, b)
        b = jnp.asarray(b)
        w = authority.blend_weight(b)
        np.testing.assert_allclose(authority.authority_action(w[None], A_H, SUB, b),
                                   methods.blend_action(s, A_H, G), atol=1e-7)
        np.testing.assert_allclose(methods.hindsight_action(s, A_H, G),
                                   w * jnp.einsum("g,gi->i", b / b.sum(), SUB) + (1 - w) * A_H, atol=1e-6)
    # A one-hot belief: hindsight optimisation is Linear blending toward that goal (here a^R_g).
    for g in range(G):
        s = state(A_H, SUB, jnp.eye(G)[g])
        np.testing.assert_allclose(methods.hindsight_action(s, A_H, G), SUB[g], atol=1e-7)
        np.testing.assert_allclose(methods.hindsight_action(s, A_H, G), methods.blend_action(s, A_H, G), atol=1e-7)
    # Uniform belief: no confidence, the human's action.
    np.testing.assert_allclose(methods.hindsight_action(state(A_H, SUB, [1 / 3] * 3), A_H, G), A_H, atol=1e-6)
    # The method index of Table 1.
    s = state(A_H, SUB, [0.2, 0.5, 0.3])
    np.testing.assert_allclose(methods.method_action(jnp.asarray(methods.METHODS.index("hindsight")), A_H * 0, s,
                                                     A_H, G), methods.hindsight_action(s, A_H, G))
    assert methods.METHOD_LABELS["hindsight"] == "Hindsight optimisation"


def test_target_authorities():
    b = jnp.asarray([0.5, 0.3, 0.2])
    alpha = authority.blend_weight(b)
    np.testing.assert_allclose(alpha, (0.5 - 1 / 3) / (2 / 3), rtol=1e-6)
    np.testing.assert_array_equal(authority.target_authority(SUB, b, "robot"), 1.0)
    np.testing.assert_allclose(authority.target_authority(SUB, b, "blend"), alpha)
    # Sub-policies 10 degrees apart: the robot leads; 90 degrees apart: blending's confidence.
    def at(deg):
        r = jnp.deg2rad(jnp.asarray(deg))
        return jnp.stack([jnp.cos(r), jnp.sin(r)], -1)

    agree, disagree, between = at([0.0, 5.0, 10.0]), at([0.0, 45.0, 90.0]), at([0.0, 22.5, 45.0])
    np.testing.assert_allclose(authority.spread_degrees(agree), 10.0, atol=1e-3)
    np.testing.assert_allclose(authority.target_authority(agree, b, "lead", 30.0), 1.0)
    np.testing.assert_allclose(authority.target_authority(disagree, b, "lead", 30.0), alpha)
    # 45 degrees with an angle of 30: halfway between 30 and 60, so half the way from alpha to 1.
    np.testing.assert_allclose(authority.target_authority(between, b, "lead", 30.0), alpha + 0.5 * (1 - alpha),
                               rtol=1e-4)
    s = state(A_H, agree, b)
    np.testing.assert_allclose(authority.target_action(s, G, "lead", 30.0), authority.predicted(agree, b), atol=1e-6)
    with pytest.raises(ValueError, match="target='nope'"):
        authority.target_authority(SUB, b, "nope")
    with pytest.raises(ValueError, match="actor_output='nope'"):
        arbitration.make_actor("paper", G, actor_output="nope")


@pytest.fixture(scope="module")
def arb_env():
    env = env_lib.BaxterReach()
    return arbitration.ArbitrationEnv(env, subpolicy.load(None, env.config), actor_output="authority")


PRETRAIN_TARGETS = ("blend", "lead")


@pytest.fixture(scope="module")
def pretrained_toward_targets(arb_env):
    """Actor params pretrained toward each of PRETRAIN_TARGETS, and held-out s_t, in one program:
    the pretraining vmapped over a traced choice of target, its 8 episodes of data and the 4
    held-out ones one rollout (the episodes `pretrain(key 0)` and `collect_states(key 3, 4)` roll
    out)."""
    config = learning.PretrainConfig(episodes=8, head_steps=400, actor_steps=800)
    key = jax.random.PRNGKey(0)
    keys = held_out.episode_keys(key, config.episodes, jax.random.PRNGKey(3), 4)
    fit = config.episodes * arb_env.env.config.episode_length

    def run(choice):
        states = learning.collect_states_from(arb_env, keys, config.robot_share)

        def actor_target(s):
            each = [authority.target_action(s, G, target, config.lead_angle) for target in PRETRAIN_TARGETS]
            return jnp.stack(each)[choice]

        params, _ = learning.pretrain(arb_env, key, config, states=states[:fit], actor_target=actor_target)
        return params, states[fit:]

    params, states = jax.jit(jax.vmap(run))(jnp.arange(len(PRETRAIN_TARGETS)))
    return params, states[0]


@pytest.mark.slow
@pytest.mark.parametrize("target", PRETRAIN_TARGETS)
def test_pretraining_toward_a_target_authority_reproduces_it(arb_env, pretrained_toward_targets, target):
    params, states = pretrained_toward_targets
    actor_params = jax.tree.map(lambda x: x[PRETRAIN_TARGETS.index(target)], params)
    actor = arbitration.actor_for(arb_env)
    a_h, sub, b = authority.split_state(states, G)
    want = authority.target_authority(sub, b, target)
    got = actor.apply(actor_params, states, authority=True)
    action_err = jnp.linalg.norm(actor.apply(actor_params, states) - authority.target_action(states, G, target), axis=-1)
    # Measured (2-core CPU, jax 0.10.2), blend / lead: mean |w - w*| 0.079 / 0.095, where a constant
    # w = 0.5 is off by 0.35; the action's mean error 0.067 / 0.082 (constant 0.5: 0.20), its
    # median 0.020 / 0.010. A few states near a tie of the scores, where alpha has a kink, carry
    # most of the error.
    assert float(jnp.mean(jnp.abs(got - want))) < 0.12, float(jnp.mean(jnp.abs(got - want)))
    assert float(jnp.mean(action_err)) < 0.1, float(jnp.mean(action_err))
    assert float(jnp.median(action_err)) < 0.03, float(jnp.median(action_err))


# The options `--preset beyond` sets over `--preset paper`, as docs/results.md states them.
BEYOND_FLAGS = ("--actor-input scores --actor-output residual --residual-bound 0.1 --unsteadiness-memory 0.95 "
                "--pretrain-target steady --steady-scale 0.25 --lead-angle 15 --actor-lr 0.0003")


def test_the_beyond_preset_is_what_the_docs_say():
    import pathlib

    from arbjax import train
    from arbjax.run.program import PRESETS

    beyond, paper = PRESETS["beyond"], PRESETS["paper"]
    assert beyond.differences(paper) == {
        "preset": ("beyond", "paper"), "actor_input": ("scores", "paper"), "actor_output": ("residual", "action"),
        "residual_bound": (0.1, 0.2), "unsteadiness_memory": (0.95, 0.0), "pretrain_target": ("steady", "robot"),
        "steady_scale": (0.25, 0.35), "lead_angle": (15.0, 30.0), "actor_lr": (0.0003, 0.001)}
    assert beyond.validate() is beyond and beyond.rule() == authority.Rule("steady", 15.0, 0.25, 0.1)
    # The paper preset is the reproduction's: the paper's actor, output, s_t and pretraining.
    assert (paper.actor_input, paper.actor_output, paper.pretrain_target) == ("paper", "action", "robot")
    assert paper.unsteadiness_memory == 0.0 and paper.rule() is None
    # The flags the docs give over --preset paper make the same config.
    config, _ = train.parse_args(["--preset", "paper"] + BEYOND_FLAGS.split())
    assert config.replace(preset="beyond") == beyond
    docs = (pathlib.Path(__file__).parents[1] / "docs" / "results.md").read_text(encoding="utf-8")
    assert f"--preset paper {BEYOND_FLAGS}" in docs
    assert "python -m arbjax.train --preset beyond" in docs


@pytest.mark.slow
def test_the_beyond_preset_learns():
    """A tiny `--preset beyond` run (one seed, the combined reward, 8 episodes): the pretrained
    authority actor succeeds from the start, DDPG's critic fits its returns (its loss falls), and
    the actor's authority layer moves while the frozen head does not."""
    from arbjax.run.program import PRESETS, Program

    base = PRESETS["beyond"]
    config = base.replace(seeds=1, variants=("combined",), chunk=4, pretrain_episodes=4, pretrain_steps=300,
                          ddpg=base.ddpg.replace(num_episodes=8, warmup_episodes=1, actor_delay_episodes=1,
                                                 batch_size=32, buffer_size=2000))
    program = Program(config.validate())
    state0 = program.initial_state()
    state, first = program.run_chunk(state0, program.variant_ids)
    state, second = program.run_chunk(state, program.variant_ids)
    success = np.concatenate([np.asarray(first["env/goal_reached"]), np.asarray(second["env/goal_reached"])], -1)
    loss = np.concatenate([np.asarray(first["critic_loss"]), np.asarray(second["critic_loss"])], -1)[0]
    assert (success > 0).mean() >= 0.6, success
    updated = loss[loss > 0]
    assert updated[-2:].mean() < updated[:2].mean(), loss
    head0, head = state0.actor_params["params"]["head"], state.actor_params["params"]["head"]
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(head0), jax.tree.leaves(head)))
    moved = np.abs(np.asarray(state.actor_params["params"]["Dense_3"]["kernel"])
                   - np.asarray(state0.actor_params["params"]["Dense_3"]["kernel"])).max()
    assert moved > 0
