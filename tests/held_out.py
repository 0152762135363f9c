"""The pretraining tests' data: the episodes `learning.pretrain(key)` rolls out and held-out
ones, as one array of episode keys, so that one rollout (`learning.collect_states_from`) in the
pretraining's own program gives both."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def episode_keys(key: jax.Array, episodes: int, held_out_key: jax.Array, held_out: int) -> jax.Array:
    """The keys of `pretrain(key)`'s `episodes` rollouts, then those of
    `collect_states(held_out_key, held_out)`'s."""
    data_key = jax.random.split(key, 5)[0]  # pretrain's key_data
    return jnp.concatenate([jax.random.split(data_key, episodes), jax.random.split(held_out_key, held_out)])
