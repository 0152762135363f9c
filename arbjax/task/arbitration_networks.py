"""The arbitration agent's networks (Sec. IV-F): the head, the actor and the critic, with the
head frozen after pretraining and its features cached in the replay buffer."""

from __future__ import annotations

from typing import Protocol

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from arbjax import ddpg, vonmises
from arbjax.task import authority as authority_lib
from arbjax.task import state as s_t


class ActorOptions(Protocol):
    """What picks a task's actor (`arbitration.ArbitrationEnv` has these)."""

    actor_input: str
    actor_output: str
    memory: bool
    rule: authority_lib.Rule | None
    num_goals: int
    vonmises_config: vonmises.VonMisesConfig


class Head(nn.Module):
    """s_t without a^H -> three dense layers of 32 -> 2 (the paper's "head")."""

    @nn.compact
    def __call__(self, x):
        for _ in range(3):
            x = nn.relu(nn.Dense(32)(x))
        return nn.Dense(2)(x)


ACTOR_INPUTS = ("paper", "scores", "decision", "state")  # what the layers after the frozen head read (`Actor`)
# What the actor's last layer outputs (`Actor.output`): a^S itself (the paper's), the robot's
# authority w over [a^H, a^R_pred] (`arbjax.task.authority`), or a bounded residual over a rule's
# authority (`authority.Rule`).
ACTOR_OUTPUTS = ("action", "authority", "residual")


def _join_head(head, s, scores: int = 0, decision: vonmises.VonMisesConfig | None = None, state: bool = False,
               mix: int = 0, memory: int = 0):
    """[head(s_t \\ a^H), a^H]: the head's output on s_t without a^H (its first two entries),
    then a^H; with `state`, s_t without a^H after them; with `scores` = G > 0 the G goal scores b
    of s_t after that; with `decision` (a `VonMisesConfig`, needs `scores`) the FVMM's verdict
    on s_t's sub-policies and scores, 1.0 at a decision point, the same test Algorithm 2's reward
    makes; with `memory` = G > 0 the user's unsteadiness u_t, s_t's last entry; with `mix` = G > 0
    last the G sub-policies' actions and the G scores, which an actor that outputs an authority
    mixes (`Actor.output`)."""
    rest = s_t.without_user(s)
    parts = [head(rest), s[..., :s_t.USER]] + ([rest] if state else [])
    if scores:
        p = s_t.unpack(s, scores)
        parts.append(p.scores)
        if decision is not None:
            parts.append(vonmises.is_decision_point(p.sub_actions, p.scores, decision)[..., None].astype(s.dtype))
    if memory:
        u = s_t.unpack(s, memory).unsteadiness
        if u.shape[-1] != 1:
            raise ValueError(f"s_t of length {s.shape[-1]} holds no unsteadiness entry for {memory} goals")
        parts.append(u)
    if mix:
        p = s_t.unpack(s, mix)
        parts.append(jnp.concatenate([p.sub_actions.reshape(s.shape[:-1] + (2 * mix,)), p.scores], -1))
    return jnp.concatenate(parts, -1)


def head_features(params, s, scores: int = 0, decision: vonmises.VonMisesConfig | None = None,
                  state: bool = False, mix: int = 0, memory: int = 0):
    """[head(s_t \\ a^H), a^H (, s_t \\ a^H) (, b (, decision point)) (, u) (, a^R_1..G, b)]: what
    the actor's and the critic's layers after the head read, from the `params` of either network
    (their "head" entry)."""
    return _join_head(lambda x: Head().apply({"params": params["params"]["head"]}, x), s, scores, decision, state,
                      mix, memory)


class Actor(nn.Module):
    """[head(s_t \\ a^H), a^H] -> three dense layers of 16 -> tanh -> a^S (Sec. IV-F).

    Beyond the paper, the layers after the head can read more of s_t (`--actor-input`):
    - `scores` = G > 0 (`scores`): the G goal scores b_t. The paper's layers see only the head's
      2-D output, trained to be the highest-score sub-policy, and a^H, so they cannot tell a
      confident prediction from an ambiguous one.
    - `decision`, a `VonMisesConfig` (`decision`, with `scores`): also whether s_t is a decision
      point, the FVMM test that decides Algorithm 2's reward, so the critic can tell which of
      its two targets applies.
    - `state` (`state`): all of s_t, the G sub-policies' actions among it, so the layers can weigh
      every goal's action by its score, where the head hands them only the leading one.
    - `memory` = G > 0: the user's unsteadiness u_t, where s_t holds it (`ArbitrationEnv`'s
      `unsteadiness_memory`), so the authority can depend on how steady the user has been.
    The last layer (`output`, `--actor-output`): "action", a^S = tanh(.) (the paper's); or
    "authority", w = sigmoid(.) and a^S = w a^R_pred + (1 - w) a^H (`authority.authority_action`),
    so that Direct control (w = 0), full robot authority (w = 1) and Linear blending (w = alpha)
    are among its policies, a^S always lies between the human's action and the prediction, and the
    authority is readable at every step (`authority=True` returns w). It reads the G sub-policy
    actions and scores of s_t (`mix` = G) beside the other features. "residual": w = clip(w* +
    bound tanh(.), 0, 1) around the authority w* of `rule` (`authority.Rule`), so DDPG refines the
    rule within `bound` of it and z = 0 is the rule exactly.
    `features` (optional) are `head_features` computed beforehand (s is then not read)."""

    scores: int = 0
    decision: vonmises.VonMisesConfig | None = None
    state: bool = False
    output: str = "action"
    mix: int = 0  # G where `output` is "authority", else 0
    memory: int = 0  # G where s_t ends with the user's unsteadiness, else 0
    rule: authority_lib.Rule | None = None  # the rule a "residual" output refines

    @nn.compact
    def __call__(self, s, features=None, authority: bool = False):
        if features is None:
            features = _join_head(Head(name="head"), s, self.scores, self.decision, self.state, self.mix,
                                  self.memory)
        x = features
        for _ in range(3):
            x = nn.relu(nn.Dense(16)(x))
        if self.output == "action":
            return jnp.tanh(nn.Dense(2)(x))
        g, n = self.mix, features.shape[-1]
        a_h, tail = features[..., 2:4], features[..., n - 3 * g:]
        sub, b = tail[..., :2 * g].reshape(tail.shape[:-1] + (g, 2)), tail[..., 2 * g:]
        z = nn.Dense(1)(x)
        if self.output == "authority":
            w = jax.nn.sigmoid(z)
        else:
            u = features[..., n - 3 * g - 1] if self.memory else None
            w = self.rule.refine(self.rule.authority(sub, b, u)[..., None], z)
        return w[..., 0] if authority else authority_lib.authority_action(w, a_h, sub, b)


class Critic(nn.Module):
    """[head(s_t \\ a^H), a^H (, b (, decision point)), a^S] -> two dense layers of 128 -> Q
    (`scores`, `decision` and `state` as `Actor`'s).

    `features` (optional) are `head_features` computed beforehand (s is then not read)."""

    scores: int = 0
    decision: vonmises.VonMisesConfig | None = None
    state: bool = False
    memory: int = 0

    @nn.compact
    def __call__(self, s, a, features=None):
        if features is None:
            features = _join_head(Head(name="head"), s, self.scores, self.decision, self.state, memory=self.memory)
        x = jnp.concatenate([features, a], -1)
        for _ in range(2):
            x = nn.relu(nn.Dense(128)(x))
        return nn.Dense(1)(x)[..., 0]


def make_actor(actor_input: str, num_goals: int, vonmises_config: vonmises.VonMisesConfig | None = None,
               actor_output: str = "action", memory: bool = False, rule: authority_lib.Rule | None = None) -> Actor:
    """The actor module of an `actor_input` of `ACTOR_INPUTS` (the paper's, with the scores, with
    the scores and the decision-point verdict of `vonmises_config`, or with all of s_t) and an
    `actor_output` of `ACTOR_OUTPUTS` ("residual" refines `rule`, `authority.Rule()` when None);
    with `memory`, it reads s_t's unsteadiness entry too."""
    if actor_input not in ACTOR_INPUTS:
        raise ValueError(f"actor_input={actor_input!r}: choose from {ACTOR_INPUTS}")
    if actor_output not in ACTOR_OUTPUTS:
        raise ValueError(f"actor_output={actor_output!r}: choose from {ACTOR_OUTPUTS}")
    out = {} if actor_output == "action" else {"output": actor_output, "mix": num_goals}
    if memory:
        out["memory"] = num_goals
    if actor_output == "residual":
        out["rule"] = authority_lib.Rule() if rule is None else rule
        if out["rule"].target == "steady" and not memory:
            raise ValueError("a residual over the 'steady' rule reads the user's unsteadiness: needs memory")
    if actor_input == "paper":
        return Actor(**out)
    if actor_input == "state":
        return Actor(state=True, **out)
    decision = None
    if actor_input == "decision":
        decision = vonmises.default_config() if vonmises_config is None else vonmises_config
    return Actor(scores=num_goals, decision=decision, **out)


def actor_for(arb_env: ActorOptions) -> Actor:
    """The actor module of `arb_env`'s `actor_input` and `actor_output` (`make_actor`)."""
    return make_actor(arb_env.actor_input, arb_env.num_goals, arb_env.vonmises_config, arb_env.actor_output,
                      arb_env.memory, arb_env.rule)


def critic_for(actor: Actor) -> Critic:
    """The critic that reads what `actor` reads."""
    return Critic(scores=actor.scores, decision=actor.decision, state=actor.state, memory=actor.memory)


def _head_labels(params):
    """'frozen' for the head's leaves, 'train' for the rest (for optax.multi_transform)."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: "frozen" if any(getattr(k, "key", None) == "head" for k in path) else "train", params)


def make_networks(config: ddpg.DDPGConfig, obs_size: int, actor: Actor | None = None) -> ddpg.DDPGNetworks:
    """The paper's actor and critic with their heads frozen (optax.set_to_zero); `actor`: the
    module (`make_actor`; the paper's when None), the critic reads what it reads."""
    actor = Actor() if actor is None else actor
    critic = critic_for(actor)
    scores, decision, state, mix, memory = actor.scores, actor.decision, actor.state, actor.mix, actor.memory
    s0, a0 = np.zeros((obs_size,), np.float32), np.zeros((2,), np.float32)  # numpy: no XLA program to make them

    def frozen_head(lr):
        return optax.multi_transform({"train": optax.adam(lr), "frozen": optax.set_to_zero()}, _head_labels)

    # The heads are frozen, so the replay buffer caches their features (ddpg.FrozenFeatures).
    features = ddpg.FrozenFeatures(
        encode=lambda actor_params, critic_params, s: (
            head_features(actor_params, s, scores, decision, state, mix, memory),
            head_features(critic_params, s, scores, decision, state, memory=memory)),
        actor=lambda params, f: actor.apply(params, None, features=f),
        critic=lambda params, f, a: critic.apply(params, None, a, features=f))
    return ddpg.DDPGNetworks(
        actor=ddpg.FeedForwardNetwork(init=lambda k: actor.init(k, s0), apply=actor.apply),
        critic=ddpg.FeedForwardNetwork(init=lambda k: critic.init(k, s0, a0), apply=critic.apply),
        actor_optimizer=frozen_head(config.actor_lr),
        critic_optimizer=frozen_head(config.critic_lr),
        features=features,
        frozen=lambda params: jax.tree.map(lambda label: label == "frozen", _head_labels(params)),
    )
