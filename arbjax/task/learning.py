"""Learning the arbitration (Sec. IV-F, Algorithm 1 with Algorithm 2's reward): the pretraining
of the actor and the critic's head, and the training program of one agent (`make_trainer`),
which `arbjax.run.program.Program` vmaps over seeds and reward variants."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from arbjax import ddpg
from arbjax._validate import Fields
from arbjax.task import authority
from arbjax.task import state as s_t
from arbjax.task.arbitration import (
    ArbitrationEnv,
    Head,
    critic_for,
    make_networks,
    predicted_action,
)


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """Sec. IV-F pretraining: the head imitates the highest-score sub-policy, then the actor
    imitates `target`'s action (`authority.TARGETS`: "robot", the paper's, is that sub-policy too;
    "blend", "lead" and "steady" are authorities between a^H and it, `lead_angle` the angle of
    the last two, `steady_scale` the unsteadiness at which "steady" stops trusting the user)."""

    episodes: int = 16  # rollouts whose states are the pretraining data
    head_steps: int = 800
    actor_steps: int = 800
    batch_size: int = 256
    learning_rate: float = 3e-3
    robot_share: float = 0.5  # rollouts move with a^R_{argmax b} mixed in this share with a^H
    target: str = "robot"
    lead_angle: float = 30.0  # degrees
    steady_scale: float = 0.35  # units of the top speed

    def validate(self) -> PretrainConfig:
        check = Fields(self)
        check.integer("episodes", "head_steps", "actor_steps", "batch_size", low=1)
        check.number("learning_rate", low=0, high=1, open_low=True, open_high=True)
        check.number("robot_share", low=0, high=1)
        check.choice("target", authority.TARGETS)
        check.number("lead_angle", "steady_scale", low=0, open_low=True)
        return self


def collect_states(arb_env: ArbitrationEnv, key: jax.Array, episodes: int, robot_share: float) -> jax.Array:
    """s_t of rollouts that blend the user with the predicted sub-policy: (episodes * T, obs)."""
    return collect_states_from(arb_env, jax.random.split(key, episodes), robot_share)


def collect_states_from(arb_env: ArbitrationEnv, keys: jax.Array, robot_share: float) -> jax.Array:
    """`collect_states` of one episode for each of `keys` (episodes, ...): (episodes * T, obs)."""
    horizon = arb_env.env.config.episode_length

    def episode(key):
        state = arb_env.reset(key)

        def body(s, _):
            g = arb_env.num_goals
            a = robot_share * predicted_action(s.obs, g) + (1 - robot_share) * s.user_action
            return arb_env.step(s, a), s.obs

        return jax.lax.scan(body, state, None, length=horizon)[1]

    return jax.vmap(episode)(keys).reshape(-1, arb_env.observation_size)


def pretrain(arb_env: ArbitrationEnv, key: jax.Array, config: PretrainConfig | None = None, *,
             states: jax.Array | None = None, actor_target: Callable[[jax.Array], jax.Array] | None = None):
    """Pretrained (actor_params, critic_params): full robot authority at the start of training
    (or the authority of `config.target`).

    1. the head learns to output a^R_{argmax b} from s_t without a^H;
    2. with the head frozen, the rest of the actor learns to output it too (or the target's action);
    3. the critic's head is the pretrained head (the rest of the critic is freshly drawn).
    Pure and jit/vmap-able (one per seed). `states` (N, obs) are the s_t to fit instead of
    `collect_states` of `config.episodes` rollouts; `actor_target(states) -> (N, 2)` is the action
    the actor imitates instead of `config.target`'s (a traced choice of target, say).
    """
    config = (PretrainConfig() if config is None else config).validate()
    if config.target == "steady" and not arb_env.memory and actor_target is None:
        raise ValueError("pretraining target 'steady' reads the user's unsteadiness: the task needs "
                         "unsteadiness_memory > 0")
    key_data, key_actor, key_critic, key_head, key_act = jax.random.split(key, 5)
    if states is None:
        states = collect_states(arb_env, key_data, config.episodes, config.robot_share)
    target = predicted_action(states, arb_env.num_goals)
    # What the actor imitates: the head's target itself (the paper's), or the target authority's.
    if actor_target is not None:
        actor_target = actor_target(states)
    elif config.target == "robot":
        actor_target = target
    else:
        actor_target = authority.target_action(states, arb_env.num_goals, config.target, config.lead_angle,
                                               config.steady_scale)
    actor = arb_env.actor()
    critic = critic_for(actor)
    actor_params = actor.init(key_actor, states[0])
    critic_params = critic.init(key_critic, states[0], jnp.zeros(2))
    n = states.shape[0]
    head = Head()

    def fit(params, loss_fn, steps, key, target):
        opt = optax.adam(config.learning_rate)

        def step(carry, key):
            p, s = carry
            idx = jax.random.randint(key, (config.batch_size,), 0, n)
            grads = jax.grad(loss_fn)(p, states[idx], target[idx])
            updates, s = opt.update(grads, s, p)
            return (optax.apply_updates(p, updates), s), None

        return jax.lax.scan(step, (params, opt.init(params)), jax.random.split(key, steps))[0][0]

    head_params = fit(actor_params["params"]["head"],
                      lambda p, s, t: jnp.mean(jnp.sum((head.apply({"params": p}, s_t.without_user(s)) - t) ** 2, -1)),
                      config.head_steps, key_head, target)
    actor_params = {"params": {**actor_params["params"], "head": head_params}}
    rest = {k: v for k, v in actor_params["params"].items() if k != "head"}

    def actor_loss(p, s, t):
        full = {"params": {**p, "head": jax.lax.stop_gradient(head_params)}}
        return jnp.mean(jnp.sum((actor.apply(full, s) - t) ** 2, -1))

    rest = fit(rest, actor_loss, config.actor_steps, key_act, actor_target)
    actor_params = {"params": {**rest, "head": head_params}}
    critic_params = {"params": {**critic_params["params"], "head": head_params}}
    return actor_params, critic_params


# ------------------------------------------------------------------ the training program
@struct.dataclass
class Trainer:
    """The compiled training program's pieces: `init(key, variant)` and `run_episodes`;
    `init_shapes(key, variant)`, for `jax.eval_shape`, is `init`'s state from networks
    initialised afresh instead of pretrained: the same structure, shapes and dtypes, without
    tracing the pretraining."""

    init: Any = struct.field(pytree_node=False)
    run_episodes: Any = struct.field(pytree_node=False)
    init_shapes: Any = struct.field(pytree_node=False, default=None)


def make_trainer(arb_env: ArbitrationEnv, config: ddpg.DDPGConfig,
                 pretrain_config: PretrainConfig | None = None,
                 networks: ddpg.DDPGNetworks | None = None) -> Trainer:
    """Per-seed program: pretraining then DDPG with hindsight relabelling (Algorithms 1, 2).

    `init(key, variant) -> TrainState` pretrains and builds the DDPG state; `run_episodes(state,
    variant, n, start_episode=None)` runs n episodes (n and start_episode static; see
    `ddpg.TrainFns`). Both are pure: `jax.vmap` over (keys, variants)
    trains seeds and reward variants together. `networks`: the paper's (`make_networks`, the
    default); pretraining fills their parameters.
    """
    pretrain_config = (PretrainConfig() if pretrain_config is None else pretrain_config).validate()
    if networks is None:
        networks = make_networks(config, arb_env.observation_size, arb_env.actor())

    def fns(variant, actor_params=None, critic_params=None):
        relabel = arb_env.relabel(variant)
        nets = networks.replace(actor_params=actor_params, critic_params=critic_params)
        return ddpg.make_train_fns(config, arb_env, relabel=relabel, networks=nets)

    def init(key, variant):
        key_pre, key_train = jax.random.split(key)
        actor_params, critic_params = pretrain(arb_env, key_pre, pretrain_config)
        return fns(variant, actor_params, critic_params).init(key_train)

    def init_shapes(key, variant):
        return fns(variant).init(jax.random.split(key)[1])

    def run_episodes(train_state, variant, num_episodes: int, start_episode: int | None = None):
        return fns(variant).run_episodes(train_state, num_episodes, start_episode)

    return Trainer(init=init, run_episodes=run_episodes, init_shapes=init_shapes)
