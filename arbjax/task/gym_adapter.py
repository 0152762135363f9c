"""The arbitration task as one Gymnasium environment (numpy in and out), for SB3 / CleanRL users.

`ArbitrationGymEnv` wraps `arbitration.ArbitrationEnv` (BaxterReach, the robot sub-policies,
the intent scores and a simulated user drawn per episode) behind `gymnasium.Env`:

* observation: the paper's s_t, `(17,)` float32 for G = 3 goals;
* action: a^S in `[-1, 1]^2` (normalised by the top speed; clipped to the box, then its norm
  to 1, as arbjax's DDPG does);
* reward: the paper's combined reward r_t = R_agree + R_speed + R_env (variant "combined"), or
  R_env alone (variant "env");
* `terminated` when the true goal is reached, `truncated` at the time limit (80 steps).

Per-step reward equals the hindsight relabel. Algorithm 2 is computed in hindsight in arbjax
(`ArbitrationEnv.relabel`) only because the *agent* may not see the true goal g* during
the episode. Every term of it is a function of step t alone: a^H_t, a^R_t, b_t of s_t, the
executed a^S_t, the FVMM verdict at (a^R_t, b_t), and g*, which the environment knows from
the reset on. So the environment can pay it at step t:

    multimodal_t = vonmises.is_decision_point(a^R_t, b_t)
    r_t = R_env,t + [variant = combined] * agreement_reward(a^H_t, a^R_t, b_t, a^S_t, g*, multimodal_t)

`ArbitrationEnv.step_reward` is exactly its `relabel` applied to one row of the episode buffer, so an SB3
agent on this env sees the rewards arbjax's DDPG writes into its replay buffer
(`tests/test_gym_adapter.py` checks this on a rollout). g* never reaches the observation.

Under the hood one jitted reset and one jitted step per `ArbitrationEnv` (shared by every
adapter built on it, compiled on first use); each `step` is one dispatch and one small
device-to-host copy.

The pure core (`make_core`, `first_episode_key`) needs only JAX. The
`gymnasium.Env` class needs gymnasium (`pip install "gymnasium>=1.0,<2"`, or the `bench`
extra); the `arbjax` package never imports this module, so gymnasium stays optional.
"""

from __future__ import annotations

import functools
import weakref
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from arbjax import compilation, subpolicy
from arbjax import env as env_lib
from arbjax.task import arbitration

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError:  # the pure core works without gymnasium; the Env class raises on use
    gym = None
    spaces = None

ENV_ID = "arbjax/Arbitration-v0"


class Core(NamedTuple):
    """The pure single-environment functions the adapter jits.

    Attributes:
      reset: `reset(key) -> ArbState`.
      step: `step(state, action (2,), combined ()) -> (state, reward (), terms)`; `action`
        is clipped to `[-1, 1]` first (DDPG's action box), `terms` as in `ArbitrationEnv.step_reward`.
    """

    reset: Callable[[jax.Array], arbitration.ArbState]
    step: Callable[..., tuple[arbitration.ArbState, jax.Array, dict[str, jax.Array]]]


def make_core(arb_env: arbitration.ArbitrationEnv) -> Core:
    """`Core` of `arb_env` (pure, jit/vmap-able)."""

    def step(state, action, combined):
        action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        next_state = arb_env.step(state, action)
        reward, terms = arb_env.step_reward(next_state, combined)
        return next_state, reward, terms

    return Core(reset=arb_env.reset, step=step)


def seed_key(seed: int) -> jax.Array:
    """The PRNG key chain `reset(seed=seed)` starts: (2,) uint32 from numpy's SeedSequence.

    `jax.random.PRNGKey` keeps only the low 32 bits of a seed without x64, so large gym seeds
    would collide; SeedSequence hashes the whole integer.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed={seed!r} must be a non-negative integer")
    return jnp.asarray(np.random.SeedSequence(int(seed)).generate_state(2, np.uint32))


def _next_episode(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    key_chain, key_episode = jax.random.split(key)
    return key_chain, key_episode


def first_episode_key(seed: int) -> jax.Array:
    """The key of the episode `reset(seed=seed)` starts (`Core.reset(first_episode_key(s))`
    gives the same s_0), so a vectorised JAX evaluation can replay the adapter's episodes."""
    return _next_episode(seed_key(seed))[1]


class _Compiled(NamedTuple):
    reset: Callable  # (key chain) -> (next key chain, state, obs)
    step: Callable  # (state, action, combined) -> (state, numpy-bound outputs)


_COMPILED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def compiled_core(arb_env: arbitration.ArbitrationEnv) -> _Compiled:
    """The jitted reset/step of `arb_env`, built once per environment object and shared."""
    if arb_env not in _COMPILED:
        core = make_core(arb_env)

        def reset(key):
            key, key_episode = _next_episode(key)
            state = core.reset(key_episode)
            return key, state, _host_view(state)

        def step(state, action, combined):
            state, reward, terms = core.step(state, action, combined)
            out = {**_host_view(state), "reward": reward, **terms,
                   "terminated": state.info["terminated"], "truncated": state.info["truncated"],
                   "collision": state.base.metrics["collision"], "boundary": state.base.metrics["boundary"],
                   "goal_reached": state.base.metrics["goal_reached"]}
            return state, out

        _COMPILED[arb_env] = _Compiled(reset=compilation.jit(reset), step=compilation.jit(step))
    return _COMPILED[arb_env]


def _host_view(state: arbitration.ArbState) -> dict[str, jax.Array]:
    return {"obs": state.obs, "user_index": state.user_index}


@functools.lru_cache(maxsize=8)
def default_arb_env(user_names: tuple[str, ...] = arbitration.TRAIN_USERS) -> arbitration.ArbitrationEnv:
    """BaxterReach with the packaged sub-policy and these users (cached: one per user set)."""
    env = env_lib.BaxterReach()
    return arbitration.ArbitrationEnv(env, subpolicy.load(None, env.config), user_names=user_names)


class ArbitrationGymEnv(gym.Env if gym is not None else object):
    """The arbitration task as a `gymnasium.Env` (impure: holds the episode's state).

    Args:
      arb_env: the task; default `default_arb_env(user_names)` (packaged sub-policy).
      variant: "combined" (R_agree + R_speed + R_env) or "env" (R_env).
      user_names: simulated users, one drawn per episode (ignored when `arb_env` is given).

    Seeding: `reset(seed=s)` starts the key chain `seed_key(s)`; each reset takes the next
    episode key from the chain, so the episodes after one seeded reset are reproducible.

    `info` of `step`: `is_success` (the true goal reached, SB3's key), `r_env`,
    `r_agree_speed`, `decision_point`, `collision`, `boundary`, `user`. `info` of `reset`:
    `user`. The true goal is not exposed.
    """

    metadata = {"render_modes": []}

    def __init__(self, arb_env: arbitration.ArbitrationEnv | None = None, variant: str = "combined",
                 user_names: tuple[str, ...] = arbitration.TRAIN_USERS):
        if gym is None:
            raise ImportError('ArbitrationGymEnv needs gymnasium: pip install "gymnasium>=1.0,<2"')
        if variant not in arbitration.VARIANTS:
            raise ValueError(f"variant={variant!r}: choose from {arbitration.VARIANTS}")
        self.arb_env = default_arb_env(tuple(user_names)) if arb_env is None else arb_env
        self.variant = variant
        self._combined = np.float32(variant == "combined")
        self._fns = compiled_core(self.arb_env)
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.arb_env.observation_size,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (self.arb_env.action_size,), np.float32)
        self._key: jax.Array | None = None
        self._state: arbitration.ArbState | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._key = seed_key(seed)
        elif self._key is None:
            self._key = seed_key(int(self.np_random.integers(2**63 - 1)))
        self._key, self._state, out = self._fns.reset(self._key)
        out = jax.device_get(out)
        return np.array(out["obs"], np.float32), {"user": self.arb_env.user_names[int(out["user_index"])]}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, np.float32).reshape(self.action_space.shape)
        self._state, out = self._fns.step(self._state, action, self._combined)
        out = jax.device_get(out)
        terminated = bool(out["terminated"] > 0)
        info = {
            "is_success": bool(terminated and out["goal_reached"] > 0),
            "r_env": float(out["r_env"]),
            "r_agree_speed": float(out["r_agree_speed"]),
            "decision_point": bool(out["decision_point"]),
            "collision": float(out["collision"]),
            "boundary": float(out["boundary"]),
            "user": self.arb_env.user_names[int(out["user_index"])],
        }
        return (np.array(out["obs"], np.float32), float(out["reward"]), terminated,
                bool(out["truncated"] > 0), info)


def register() -> None:
    """Registers `ENV_ID` with gymnasium, so `gymnasium.make("arbjax/Arbitration-v0")` works."""
    if gym is None:
        raise ImportError('register() needs gymnasium: pip install "gymnasium>=1.0,<2"')
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="arbjax.task.gym_adapter:ArbitrationGymEnv")
