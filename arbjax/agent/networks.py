"""The networks of `arbjax.ddpg`: the (init, apply) pairs it trains, with their optional
pretrained parameters, optimisers and frozen front end, and the default MLPs."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from arbjax.agent.ddpg_config import DDPGConfig

Params = Any
PyTree = Any


@dataclasses.dataclass(frozen=True)
class FeedForwardNetwork:
    """An ``(init, apply)`` pair (Brax ``FeedForwardNetwork`` style).

    Attributes:
        init: ``init(key) -> params``.
        apply: ``apply(params, *inputs) -> output``; must accept leading batch dims.
    """

    init: Callable[[jax.Array], Params]
    apply: Callable[..., jax.Array]


@dataclasses.dataclass(frozen=True)
class FrozenFeatures:
    """A frozen front end of the actor and the critic, whose outputs the replay buffer caches.

    Where the first layers of both networks never learn (a pretrained, frozen encoder, as the
    paper's shared "head"), their outputs for a stored state never change either, so they are
    computed once per transition, for the whole episode at once when it goes into the replay
    buffer, instead of four times per update (online and target actor and critic, on s_t and
    s_{t+1}) on the sequential path of every step.

    Attributes:
        encode: ``encode(actor_params, critic_params, obs (..., O)) -> (actor_features,
            critic_features)``, pytrees with the leading dimensions of ``obs``; it may read
            only parameters that training never changes (their optimiser zeroes them, e.g.
            ``optax.set_to_zero`` through ``optax.multi_transform``), which makes the cached
            features the ones the networks would compute at any time.
        actor: ``actor(params, actor_features) -> action``, equal to ``actor.apply(params,
            obs)`` of the network it belongs to.
        critic: ``critic(params, critic_features, action) -> q``, equal to
            ``critic.apply(params, obs, action)``.

    The target networks read the same cached features: their frozen parameters are the online
    ones (Polyak averaging of two equal values leaves them exactly as they are).
    """

    encode: Callable[[Params, Params, jax.Array], tuple[PyTree, PyTree]]
    actor: Callable[[Params, PyTree], jax.Array]
    critic: Callable[[Params, PyTree, jax.Array], jax.Array]


@dataclasses.dataclass(frozen=True)
class DDPGNetworks:
    """The actor and critic, with optional initial parameters and optimisers.

    Attributes:
        actor: ``apply(params, obs (..., O)) -> action (..., A)`` in ``[-1, 1]``
            (end in ``tanh``).
        critic: ``apply(params, obs (..., O), action (..., A)) -> q (...)``.
        actor_params: Initial actor parameters (e.g. pretrained); ``None`` draws
            them with ``actor.init``. The target actor starts as a copy.
        critic_params: Initial critic parameters, likewise.
        actor_optimizer: Replaces ``optax.adam(config.actor_lr)``; e.g.
            ``optax.multi_transform({"train": optax.adam(lr), "frozen":
            optax.set_to_zero()}, labels)`` freezes the ``"frozen"`` leaves (their
            targets then stay equal to them under Polyak averaging).
        critic_optimizer: Replaces ``optax.adam(config.critic_lr)``, likewise.
        features: Optional :class:`FrozenFeatures`: the replay buffer then stores both
            networks' frozen features of s_t and s_{t+1}, and the update reads them instead of
            recomputing the frozen layers (acting still calls ``actor.apply`` on s_t).
        frozen: Optional ``frozen(params) -> pytree of Python bools`` (the structure of
            ``params``), True for the leaves that never learn (their optimiser must zero
            their updates, as ``optax.set_to_zero`` does). The update then passes them, and
            their targets, through untouched instead of computing ``p + 0``, a Polyak average
            of two equal values and a gate for each: the same values, less work per leaf.
            Used for both networks.
    """

    actor: FeedForwardNetwork
    critic: FeedForwardNetwork
    actor_params: Params | None = None
    critic_params: Params | None = None
    actor_optimizer: optax.GradientTransformation | None = None
    critic_optimizer: optax.GradientTransformation | None = None
    features: FrozenFeatures | None = None
    frozen: Callable[[Params], PyTree] | None = None

    def replace(self, **changes: Any) -> DDPGNetworks:
        """Returns a copy with ``changes`` applied."""
        return dataclasses.replace(self, **changes)


def _final_layer_init(key: jax.Array, shape: tuple[int, ...], dtype: Any = jnp.float32) -> jax.Array:
    # Lillicrap et al. (2016), Sec. 7: small final weights keep initial actions and
    # Q estimates near zero.
    return jax.random.uniform(key, shape, dtype, -3e-3, 3e-3)


class MLP(nn.Module):
    """ReLU multilayer perceptron with a small-initialised linear output layer."""

    hidden: tuple[int, ...]
    out_size: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.out_size, kernel_init=_final_layer_init)(x)


def make_networks(config: DDPGConfig, observation_size: int, action_size: int) -> DDPGNetworks:
    """Builds the default networks: ``tanh(MLP(obs))`` and ``MLP(concat(obs, action))``.

    Args:
        config: Supplies ``actor_hidden`` and ``critic_hidden``.
        observation_size: Length of the flat observation.
        action_size: Length of the action.

    Returns:
        Networks without initial parameters or optimiser overrides.
    """
    actor = MLP(config.actor_hidden, action_size)
    critic = MLP(config.critic_hidden, 1)
    obs = jnp.zeros((observation_size,))
    act = jnp.zeros((action_size,))
    return DDPGNetworks(
        actor=FeedForwardNetwork(
            init=lambda key: actor.init(key, obs),
            apply=lambda params, o: jnp.tanh(actor.apply(params, o)),
        ),
        critic=FeedForwardNetwork(
            init=lambda key: critic.init(key, jnp.concatenate([obs, act])),
            apply=lambda params, o, a: critic.apply(params, jnp.concatenate([o, a], -1))[..., 0],
        ),
    )
