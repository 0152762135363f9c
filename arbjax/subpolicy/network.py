"""The sub-policy network and its config: `SubPolicyConfig`, the features, `SubPolicy`."""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from arbjax import env as env_lib
from arbjax._validate import Fields

NUM_FEATURES = {"position": 11, "position_velocity": 13}  # network inputs per `SubPolicyConfig.inputs`
def _task_fields(env_config: env_lib.EnvConfig) -> env_lib.EnvConfig:
    """`env_config` without what does not change a sub-policy's demonstrations: the ending rule
    (`end_at_any_goal`; the dataset discards every trajectory that reaches another object,
    under either rule) and the rewards (the planner never reads them)."""
    base = env_lib.EnvConfig()
    rewards = {f.name: getattr(base, f.name) for f in dataclasses.fields(base) if f.name.startswith("reward_")}
    return env_config.replace(end_at_any_goal=True, **rewards)


@dataclasses.dataclass(frozen=True)
class SubPolicyConfig:
    """Network and imitation settings (static)."""

    hidden: tuple[int, ...] = (128, 128, 128)
    learning_rate: float = 1e-3
    final_learning_rate: float = 1e-5
    steps: int = 20_000
    batch_size: int = 512
    holdout_fraction: float = 0.05
    weight_decay: float = 1e-5
    seed: int = 0
    inputs: str = "position"  # "position" (Sec. IV-B) or "position_velocity" (module docstring)

    @property
    def num_features(self) -> int:
        return NUM_FEATURES[self.inputs]

    def replace(self, **kwargs: Any) -> SubPolicyConfig:
        return dataclasses.replace(self, **kwargs)

    def validate(self, flags: dict[str, str] | None = None, error: type[ValueError] = ValueError) -> SubPolicyConfig:
        """Raises `error` naming the first bad field (by its name in `flags` where given, e.g. a
        command line's flag), else returns self."""
        check = Fields(self, error=error, flags=flags)
        check.integers("hidden", high=2**31 - 1, nonempty=True)  # a width XLA can index
        check.number("learning_rate", "final_learning_rate", low=0, open_low=True)
        check.integer("steps", "batch_size", low=1, high=2**31 - 1)  # int32 in the programs
        check.number("holdout_fraction", low=0, high=0.5, open_low=True, open_high=True)
        check.choice("inputs", NUM_FEATURES)
        check.number("weight_decay", low=0)
        return self


def default_config() -> SubPolicyConfig:
    return SubPolicyConfig()


class MLP(nn.Module):
    hidden: tuple[int, ...]
    out: int = 2

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = nn.gelu(nn.Dense(h)(x))
        return nn.Dense(self.out)(x)


def apply_mlp(params: Any, x: jax.Array, depth: int) -> jax.Array:
    """``MLP(hidden).apply(params, x)`` for ``depth = len(hidden)`` hidden layers, its products
    in full float32 on every platform (a GPU's default is TF32)."""
    layers = params["params"]
    for i in range(depth + 1):
        x = jnp.matmul(x, layers[f"Dense_{i}"]["kernel"], precision=jax.lax.Precision.HIGHEST) \
            + layers[f"Dense_{i}"]["bias"]
        if i < depth:
            x = nn.gelu(x)
    return x


def features(gripper_pos, gripper_vel, rot, obstacle_pos, obstacle_radius, goal_pos,
             env_config: env_lib.EnvConfig, inputs: str = "position") -> jax.Array:
    """The network input for one state and one goal: (NUM_FEATURES[inputs],) float32
    (`gripper_vel` is read only for "position_velocity")."""
    centre = jnp.asarray(env_config.workspace_center, jnp.float32)
    scale = 0.5 * env_config.workspace_size
    velocity = [gripper_vel / env_config.max_speed] if inputs == "position_velocity" else []
    return jnp.concatenate([
        (gripper_pos - centre) / scale,
        *velocity,
        rot,
        (obstacle_pos - gripper_pos) / scale,
        jnp.reshape(obstacle_radius, (1,)) / 0.05,
        (goal_pos - gripper_pos) / scale,
        (obstacle_pos - centre) / scale,
    ])


@struct.dataclass
class SubPolicy:
    """A trained sub-policy: the network's parameters and static settings."""

    params: Any
    config: SubPolicyConfig = struct.field(pytree_node=False)
    env_config: env_lib.EnvConfig = struct.field(pytree_node=False)

    def normalised(self, obs: env_lib.Observation, goal_pos: jax.Array) -> jax.Array:
        """a^R_g / max_speed for one goal position (2,), norm clipped to 1."""
        return self._normalised_at(obs, goal_pos[None])[0]

    def _normalised_at(self, obs: env_lib.Observation, goal_positions: jax.Array) -> jax.Array:
        # The K goals' inputs, then the network once on the (K, features) rows.
        x = jax.vmap(lambda g: features(obs.gripper_pos, obs.gripper_vel, obs.rot, obs.obstacle_pos,
                                        obs.obstacle_radius, g, self.env_config, self.config.inputs))(goal_positions)
        a = apply_mlp(self.params, x, len(self.config.hidden))
        norm = jnp.sqrt(jnp.sum(a * a, axis=-1, keepdims=True) + 1e-12)
        return a * jnp.minimum(1.0, 1.0 / norm)

    def __call__(self, obs: env_lib.Observation, goal_pos: jax.Array) -> jax.Array:
        """a^R_g in m/s: the planar velocity toward goal position `goal_pos` (2,)."""
        return self.env_config.max_speed * self.normalised(obs, goal_pos)

    def all_goals(self, obs: env_lib.Observation) -> jax.Array:
        """(G, 2) the sub-policy actions (m/s) for every goal of the scene."""
        return self.at(obs, obs.goal_pos)

    def at(self, obs: env_lib.Observation, goal_positions: jax.Array) -> jax.Array:
        """(K, 2) the sub-policy actions (m/s) for K goal positions (K, 2), one batched pass."""
        return self.env_config.max_speed * self._normalised_at(obs, goal_positions)


def init_params(config: SubPolicyConfig, key: jax.Array):
    return MLP(config.hidden).init(key, jnp.zeros(config.num_features, jnp.float32))
