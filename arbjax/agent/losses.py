"""DDPG's update (Lillicrap et al., 2016): the TD target, the critic's and the actor's losses
and steps, and the soft target update. `arbjax.ddpg` runs it inside Algorithm 1's loop."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax

from arbjax.agent.ddpg_config import DDPGConfig
from arbjax.agent.networks import DDPGNetworks
from arbjax.agent.replay import Transition
from arbjax.agent.types import TrainState

Params = Any


def polyak_update(target: Params, online: Params, tau: jax.typing.ArrayLike) -> Params:
    """Soft target update ``theta' <- tau * theta + (1 - tau) * theta'``.

    Args:
        target: Target parameters ``theta'``.
        online: Online parameters ``theta``, same structure.
        tau: Rate in ``(0, 1]``.

    Returns:
        The new target parameters.
    """
    return jax.tree.map(lambda t, o: t + tau * (o - t), target, online)


def td_target(
    reward: jax.typing.ArrayLike,
    terminated: jax.typing.ArrayLike,
    next_q: jax.typing.ArrayLike,
    gamma: jax.typing.ArrayLike,
) -> jax.Array:
    """DDPG critic target ``y = r + gamma * (1 - terminated) * Q'(s', mu'(s'))``.

    Truncated transitions are not terminal: they bootstrap from ``next_q``.

    Args:
        reward: ``r_i``, shape ``(N,)``.
        terminated: 1 where ``s_{i+1}`` is terminal, shape ``(N,)``.
        next_q: ``Q'(s_{i+1}, mu'(s_{i+1}))`` from the target networks, ``(N,)``.
        gamma: Discount factor.

    Returns:
        ``y``, shape ``(N,)``.
    """
    return reward + gamma * (1.0 - terminated) * next_q


def optimizers(
    config: DDPGConfig, networks: DDPGNetworks
) -> tuple[optax.GradientTransformation, optax.GradientTransformation]:
    actor_opt = networks.actor_optimizer or optax.adam(config.actor_lr)
    critic_opt = networks.critic_optimizer or optax.adam(config.critic_lr)
    return actor_opt, critic_opt


def make_update(
    config: DDPGConfig, networks: DDPGNetworks
) -> Callable[[TrainState, Transition], tuple[TrainState, dict[str, jax.Array]]]:
    """Builds one DDPG update (Lillicrap et al., 2016, Algorithm 1, inner loop).

    On a minibatch ``(s, a, r, s', d)``:

    * critic: minimise ``mean((Q(s, a) - y)^2)`` with ``y`` from :func:`td_target`
      using the target actor and critic;
    * actor: minimise ``-mean(Q(s, mu(s)))`` with the just-updated critic;
    * targets: :func:`polyak_update` of both with ``config.tau``.

    Args:
        config: Supplies ``gamma``, ``tau`` and the default learning rates.
        networks: Actor, critic and optional optimiser overrides.

    Returns:
        ``update(train_state, batch, actor_gate=True) -> (train_state, metrics)``; only the
        fields in ``TrainState.learner()`` change. ``actor_gate`` (a bool, may be traced) says
        whether the actor and its target learn. ``metrics`` holds scalar ``critic_loss``
        (before the step), ``actor_loss`` and ``q_mean``.
    """
    actor_opt, critic_opt = optimizers(config, networks)
    features = networks.features

    # The networks on s_t (at_next=False) or s_{t+1} of a batch: from the cached frozen features
    # where there are some, else from the observations.
    def actor_on(params: Params, batch: Transition, at_next: bool) -> jax.Array:
        if features is None:
            return networks.actor.apply(params, batch.next_obs if at_next else batch.obs)
        return features.actor(params, (batch.next_features if at_next else batch.features)[0])

    def critic_on(params: Params, batch: Transition, at_next: bool, action: jax.Array) -> jax.Array:
        if features is None:
            return networks.critic.apply(params, batch.next_obs if at_next else batch.obs, action)
        return features.critic(params, (batch.next_features if at_next else batch.features)[1], action)

    def freeze(new: Params, old: Params) -> Params:
        """`new`, with the frozen leaves (`networks.frozen`) taken from `old` as they are."""
        if networks.frozen is None:
            return new
        mask = networks.frozen(old)
        for flag in jax.tree.leaves(mask):
            if not isinstance(flag, bool):
                raise TypeError(f"DDPGNetworks.frozen must give Python bools, got {flag!r}")
        return jax.tree.map(lambda n, o, f: o if f else n, new, old, mask)

    def update(
        train_state: TrainState, batch: Transition, actor_gate: jax.typing.ArrayLike = True
    ) -> tuple[TrainState, dict[str, jax.Array]]:
        next_action = actor_on(train_state.target_actor_params, batch, True)
        next_q = critic_on(train_state.target_critic_params, batch, True, next_action)
        target = td_target(batch.reward, batch.terminated, next_q, config.gamma)

        def critic_loss_fn(params: Params) -> tuple[jax.Array, jax.Array]:
            q = critic_on(params, batch, False, batch.action)
            return jnp.mean(jnp.square(q - target)), q

        (critic_loss, q), grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(train_state.critic_params)
        updates, critic_opt_state = critic_opt.update(
            grads, train_state.critic_opt_state, train_state.critic_params
        )
        critic_params = optax.apply_updates(train_state.critic_params, updates)

        def actor_loss_fn(params: Params) -> jax.Array:
            return -jnp.mean(critic_on(critic_params, batch, False, actor_on(params, batch, False)))

        actor_loss, grads = jax.value_and_grad(actor_loss_fn)(train_state.actor_params)
        updates, actor_opt_state = actor_opt.update(
            grads, train_state.actor_opt_state, train_state.actor_params
        )
        actor_params = optax.apply_updates(train_state.actor_params, updates)
        # While the critic warms up (actor_gate false) the actor, its optimiser state and its
        # target stay exactly as they were.
        keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(actor_gate, n, o), new, old)  # noqa: E731
        actor_params = freeze(keep(actor_params, train_state.actor_params), train_state.actor_params)
        actor_opt_state = keep(actor_opt_state, train_state.actor_opt_state)
        target_actor = freeze(keep(polyak_update(train_state.target_actor_params, actor_params, config.tau),
                                   train_state.target_actor_params), train_state.target_actor_params)
        critic_params = freeze(critic_params, train_state.critic_params)
        target_critic = freeze(polyak_update(train_state.target_critic_params, critic_params, config.tau),
                               train_state.target_critic_params)

        train_state = train_state.replace(
            actor_params=actor_params,
            critic_params=critic_params,
            target_actor_params=target_actor,
            target_critic_params=target_critic,
            actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state,
        )
        metrics = {"critic_loss": critic_loss, "actor_loss": actor_loss, "q_mean": jnp.mean(q)}
        return train_state, metrics

    return update
