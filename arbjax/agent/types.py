"""The types DDPG's parts share: the environment protocol and the training state."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import optax
from flax import struct

from arbjax.agent.ddpg_config import DDPGConfig
from arbjax.agent.networks import DDPGNetworks
from arbjax.agent.replay import ReplayBuffer, Transition

Params = Any
PyTree = Any


class Environment(Protocol):
    """The environment interface :func:`make_train` relies on."""

    observation_size: int
    action_size: int

    def reset(self, key: jax.Array) -> Any:
        """Returns the first state of an episode."""

    def step(self, state: Any, action: jax.Array) -> Any:
        """Returns the state after applying ``action`` (shape ``(action_size,)``)."""


@struct.dataclass
class TrainState:
    """Everything that changes during training."""

    actor_params: Params  # theta^mu
    critic_params: Params  # theta^Q
    target_actor_params: Params  # theta^mu'
    target_critic_params: Params  # theta^Q'
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    buffer: ReplayBuffer  # R
    key: jax.Array  # PRNG key for everything after init
    episode: jax.Array  # () int32, episodes completed
    env_steps: jax.Array  # () int32, valid environment steps taken
    num_updates: jax.Array  # () int32, DDPG updates applied

    def learner(self) -> tuple[Params, ...]:
        """The fields a DDPG update changes, in :data:`LEARNER_FIELDS` order."""
        return tuple(getattr(self, f) for f in LEARNER_FIELDS)


LEARNER_FIELDS = (
    "actor_params",
    "critic_params",
    "target_actor_params",
    "target_critic_params",
    "actor_opt_state",
    "critic_opt_state",
)


def as_float(x: jax.typing.ArrayLike) -> jax.Array:
    return jnp.asarray(x, jnp.float32)


def with_learner(train_state: TrainState, learner: tuple) -> TrainState:
    """`train_state` with the learner fields (`TrainState.learner()`'s order) replaced."""
    return train_state.replace(**dict(zip(LEARNER_FIELDS, learner, strict=True)))


class Parts(NamedTuple):
    """What Algorithm 1's steps share: the config, the env, the networks and their update."""

    config: DDPGConfig
    env: Environment
    relabel: Callable[[Transition, Any], jax.Array]
    networks: DDPGNetworks
    actor_opt: Any
    critic_opt: Any
    update: Callable
