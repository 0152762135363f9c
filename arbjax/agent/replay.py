"""The replay buffer of `arbjax.ddpg`: transitions and a fixed-capacity ring buffer of them. Pure."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

PyTree = Any


@struct.dataclass
class Transition:
    """One environment step ``(s_t, a_t, r_t, s_{t+1})`` and its flags.

    Leading dimensions are ``()`` for one step, ``(T,)`` for an episode buffer,
    ``(buffer_size,)`` in the replay buffer and ``(batch_size,)`` for a minibatch.
    """

    obs: jax.Array  # (..., observation_size) float32, s_t
    action: jax.Array  # (..., action_size) float32 in [-1, 1], a_t (with noise)
    reward: jax.Array  # (...) float32, env reward (relabelled once in the buffer)
    next_obs: jax.Array  # (..., observation_size) float32, s_{t+1}
    terminated: jax.Array  # (...) float32 0/1: s_{t+1} is terminal (no bootstrap)
    truncated: jax.Array  # (...) float32 0/1: cut by a time limit (bootstrap)
    valid: jax.Array  # (...) float32 0/1: a real step, the episode had not ended
    extras: PyTree = struct.field(default_factory=dict)  # env's info["extras"]
    # With `DDPGNetworks.features`: (actor, critic) features of s_t and of s_{t+1}, cached.
    features: PyTree = struct.field(default_factory=dict)
    next_features: PyTree = struct.field(default_factory=dict)


@struct.dataclass
class ReplayBuffer:
    """Fixed-capacity ring buffer of transitions."""

    data: Transition  # leaves (capacity, ...)
    pointer: jax.Array  # () int32, the next slot to write
    size: jax.Array  # () int32, filled slots, <= capacity


def replay_buffer_init(example: Transition, capacity: int) -> ReplayBuffer:
    """Creates an empty replay buffer.

    Args:
        example: One transition (no leading dimension); only shapes and dtypes are
            used.
        capacity: Number of slots (static).

    Returns:
        A buffer of zeros with ``pointer = size = 0``.
    """
    data = jax.tree.map(lambda x: jnp.zeros((capacity, *jnp.shape(x)), jnp.result_type(x)), example)
    return ReplayBuffer(data=data, pointer=jnp.int32(0), size=jnp.int32(0))


def replay_buffer_add(buffer: ReplayBuffer, transitions: Transition) -> ReplayBuffer:
    """Writes the valid transitions of a ``(T, ...)`` batch, wrapping around.

    The ``k``-th valid transition goes to slot ``(pointer + k) % capacity`` with
    ``k = cumsum(valid) - 1``; invalid ones get the out-of-range index ``capacity``
    and are dropped by the scatter. The pointer advances by the number of valid
    transitions, so masked steps never overwrite live data. Cost is O(T), never
    O(capacity). Requires ``T <= capacity`` (checked by :meth:`DDPGConfig.validate`).

    Args:
        buffer: The buffer.
        transitions: Leaves with leading dimension ``T``; ``valid`` selects rows.

    Returns:
        The updated buffer.
    """
    capacity = buffer.data.reward.shape[0]
    valid = transitions.valid > 0
    count = jnp.sum(valid, dtype=jnp.int32)
    offset = jnp.cumsum(valid, dtype=jnp.int32) - 1
    index = jnp.where(valid, (buffer.pointer + offset) % capacity, capacity)
    data = jax.tree.map(lambda b, x: b.at[index].set(x, mode="drop"), buffer.data, transitions)
    return ReplayBuffer(
        data=data,
        pointer=(buffer.pointer + count) % capacity,
        size=jnp.minimum(buffer.size + count, capacity),
    )


def replay_buffer_sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> Transition:
    """Samples ``batch_size`` filled slots uniformly, with replacement, in O(batch).

    Args:
        buffer: A buffer with ``size >= 1`` (an empty one returns its zero slots).
        key: PRNG key, consumed.
        batch_size: Minibatch size (static).

    Returns:
        A :class:`Transition` with leading dimension ``batch_size``.
    """
    return replay_buffer_gather(buffer, replay_buffer_indices(buffer, key, (batch_size,)))


def replay_buffer_indices(buffer: ReplayBuffer, key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Slot indices of filled slots, uniform with replacement, of any (static) ``shape``: the
    draws of many minibatches at once (e.g. an episode's, from a buffer it does not change)."""
    return jax.random.randint(key, shape, 0, buffer.size)


def replay_buffer_gather(buffer: ReplayBuffer, index: jax.Array) -> Transition:
    """The transitions at slot ``index`` (any shape), leading dimensions ``index.shape``."""
    return jax.tree.map(lambda x: x[index], buffer.data)
