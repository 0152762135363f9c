"""Simulated teleoperators (Section IV-E), plus two failure modes from other shared-autonomy work.

A user maps the observation and its true goal to a planar gripper velocity (m/s), clipped in
norm to `max_speed`. The paper's three users:

- ``noisy``: the robot's sub-policy for the true goal plus noise each step. The noise size is
  relative to the top speed: `noise` = 0.5 or 1.0 (Table 1) means, per axis, a Gaussian of
  standard deviation `noise * max_speed` (`noise_kind="gaussian"`) or a uniform draw in
  +-`noise * max_speed` (`"uniform"`, the paper's users in `arbjax.task.arbitration`) before clipping. With `keep_speed` the noisy
  command is rescaled to the sub-policy's speed: the noise turns the direction only (the users
  of `arbjax.task.arbitration` work this way, so that a noisy user is slowed by no clipping).
- ``straight``: straight at the true goal at `speed_scale * max_speed`, ignoring the obstacle.
- ``biased``: the sub-policy for a misperceived goal, the true goal shifted by an offset drawn
  at `init` and kept for the whole episode; no per-step noise. The paper's user "misperceives
  the goal location ... perceiving the goal closer than it actually is" and "adds a random
  offset to the goal position": with `bias_toward_user` (the default) the offset is uniform
  over the sector of radius `bias` (m) and half-angle `bias_spread` (rad) that points from the
  goal back toward where the gripper starts, so the perceived goal lies short of the real one;
  without it, uniform over the whole disc (the "legacy" reading, for the ablation).

Beyond the paper:

- ``laggy``: with probability `lag_prob` repeats its previous action (a stale command), else
  acts as the noisy user. Before its first action the previous action is zero, so a lag on
  the first step is a late start.
- ``noop``: the noisy user, but a two-state Markov chain switches it off (zero action) with
  probability `p_stop` per responding step and back on with probability `p_resume` per
  stopped step, so it stops for stretches of mean length 1 / p_resume and a fraction
  p_stop / (p_stop + p_resume) of the steps in the long run. Episodes start responding.

Setting `noise = 0` gives laggy and noop users on top of the clean sub-policy.

A real person, recorded (`arbjax.teleop`), is the user `recorded_action`: a policy indexed by
the time step that replays the recorded actions open-loop; it is not one of the modes above
(it needs the step, not the observation) and `arbjax.evaluate --recorded` drives it.

Every mode shares one `UserState` pytree, so `make_user_switch` can pick the mode by a traced
index and one compiled program can evaluate many modes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from arbjax._validate import Fields
from arbjax.robot.command import clip_norm, unit_command  # noqa: F401 - the users' action conventions

MODES = ("noisy", "straight", "biased", "laggy", "noop")

SubPolicy = Callable[[Any, jax.Array], jax.Array]
"""`subpolicy(obs, goal_pos) -> action`: the robot's goal-conditioned policy, (2,) m/s."""


@struct.dataclass
class UserConfig:
    """Configuration of a simulated user.

    `mode` is static (it picks the code); the numeric fields are traced leaves, so a sweep over
    them can be a `vmap`.

    Attributes:
        mode: one of "noisy", "straight", "biased", "laggy", "noop".
        max_speed: top speed (m/s), > 0; every action is clipped to this norm.
        noise: noisy/laggy/noop users: per-axis noise std as a multiple of `max_speed`, >= 0.
        speed_scale: straight user: speed as a multiple of `max_speed`, >= 0.
        bias: biased user: radius (m) of the sector (or disc) the goal offset is drawn from, >= 0.
        bias_spread: biased user: half-angle (rad) of that sector, in [0, pi].
        bias_toward_user: biased user: the sector faces the gripper's start (static; module
            docstring); False: the whole disc.
        lag_prob: laggy user: probability of repeating the previous action, in [0, 1].
        p_stop: noop user: probability per responding step of stopping, in [0, 1].
        p_resume: noop user: probability per stopped step of resuming, in [0, 1].
        noise_kind: noisy/laggy/noop users: "gaussian" or "uniform" (static; module docstring).
        keep_speed: noisy/laggy/noop users: rescale the noisy command to the sub-policy's own
            speed, so the noise turns the direction but does not change the speed (static).
    """

    mode: str = struct.field(pytree_node=False, default="noisy")
    keep_speed: bool = struct.field(pytree_node=False, default=False)
    noise_kind: str = struct.field(pytree_node=False, default="gaussian")
    bias_toward_user: bool = struct.field(pytree_node=False, default=True)
    max_speed: float = 0.15
    noise: float = 0.5
    speed_scale: float = 1.0
    bias: float = 0.05
    bias_spread: float = 0.7854
    lag_prob: float = 0.3
    p_stop: float = 0.05
    p_resume: float = 0.2

    def __post_init__(self):
        check = Fields(self, placeholders=True)
        check.choice("mode", MODES)
        check.choice("noise_kind", ("gaussian", "uniform"))
        check.number("max_speed", low=0, open_low=True)
        check.number("noise", "speed_scale", "bias", low=0)
        check.number("bias_spread", low=0, high=3.1416)  # [0, pi]
        check.number("lag_prob", "p_stop", "p_resume", low=0, high=1)


def default_config() -> UserConfig:
    """The default user: noisy, noise 0.5 (Table 1), top speed 0.15 m/s."""
    return UserConfig()


@struct.dataclass
class UserState:
    """Per-episode user memory, the same pytree for every mode.

    Attributes:
        offset: biased user's goal offset (m), zero for the other modes. (2,) float32
        prev_action: the last action returned, zero before the first. (2,) float32
        stopped: noop user's switch, True while it is not responding. () bool
    """

    offset: jax.Array  # (2,) float32
    prev_action: jax.Array  # (2,) float32
    stopped: jax.Array  # () bool


class User(NamedTuple):
    """A simulated user as pure functions.

    Attributes:
        init: `init(key, obs, true_goal) -> UserState`.
        act: `act(key, obs, true_goal, user_state) -> (action, UserState)`, action (2,) m/s.
        query: `query(obs, true_goal, user_state) -> goal_pos (2,)`: the one goal position at
            which `act` evaluates the sub-policy this step (the true goal's, or the biased
            user's misperceived one; the straight user never uses it).
        act_given: `act_given(key, obs, true_goal, user_state, sub_action) -> (action,
            UserState)`: `act` with the sub-policy's action at `query(...)` passed in instead
            of computed, so a caller that evaluates the sub-policy anyway (for every goal) can
            fold the user's query into the same batched pass. `act(...) == act_given(...,
            subpolicy(obs, query(...)))`.
    """

    init: Callable[[jax.Array, Any, jax.typing.ArrayLike], UserState]
    act: Callable[[jax.Array, Any, jax.typing.ArrayLike, UserState], tuple[jax.Array, UserState]]
    query: Callable[[Any, jax.typing.ArrayLike, UserState], jax.Array]
    act_given: Callable[[jax.Array, Any, jax.typing.ArrayLike, UserState, jax.Array],
                        tuple[jax.Array, UserState]]


def _unit(x: jax.Array) -> jax.Array:
    """x / ||x||, and zero for x = 0 (no NaN value or gradient)."""
    sq = jnp.sum(jnp.square(x), axis=-1, keepdims=True)
    positive = sq > 0
    return jnp.where(positive, x * jax.lax.rsqrt(jnp.where(positive, sq, 1.0)), 0.0)


def _true_goal_pos(obs, true_goal: jax.typing.ArrayLike) -> jax.Array:
    return jnp.asarray(obs.goal_pos)[true_goal]


def _noisy_action(key: jax.Array, mean: jax.Array, config: UserConfig):
    """`mean` (the sub-policy's action) plus noise * max_speed times N(0, I) noise
    (`noise_kind` "gaussian") or U(-1, 1) per axis ("uniform"), before clipping."""
    if config.noise_kind == "uniform":
        noise = jax.random.uniform(key, mean.shape, mean.dtype, -1.0, 1.0)
    else:
        noise = jax.random.normal(key, mean.shape, mean.dtype)
    noisy = mean + config.noise * config.max_speed * noise
    if config.keep_speed:
        speed = jnp.sqrt(jnp.sum(jnp.square(mean), axis=-1, keepdims=True))
        return _unit(noisy) * speed
    return noisy


def _disc_sample(key: jax.Array, radius: jax.typing.ArrayLike, dtype) -> jax.Array:
    """Uniform in the disc of `radius`: r = radius * sqrt(u1), angle = 2 pi u2."""
    return _sector_sample(key, radius, jnp.pi, jnp.asarray([1.0, 0.0], dtype), dtype)


def _sector_sample(key: jax.Array, radius: jax.typing.ArrayLike, half_angle: jax.typing.ArrayLike,
                   direction: jax.Array, dtype) -> jax.Array:
    """Uniform in the sector of `radius` and `half_angle` around the unit vector `direction`:
    r = radius * sqrt(u1), angle = atan2(direction) + half_angle * (2 u2 - 1)."""
    u = jax.random.uniform(key, (2,), dtype)
    r = radius * jnp.sqrt(u[0])
    angle = jnp.arctan2(direction[1], direction[0]) + half_angle * (2.0 * u[1] - 1.0)
    return r * jnp.stack([jnp.cos(angle), jnp.sin(angle)])


def make_user(config: UserConfig, subpolicy: SubPolicy) -> User:
    """Build the simulated user of `config.mode`.

    Args:
        config: user configuration; `mode` picks the behaviour (module docstring).
        subpolicy: `subpolicy(obs, goal_pos) -> action (2,)`, the robot's goal-conditioned
            policy evaluated for a goal position, used by the noisy, biased, laggy and noop
            users. `obs` needs `gripper_pos` (2,) and `goal_pos` (G, 2).

    Returns:
        A `User`. Its functions are pure and can be jitted and vmapped; `true_goal` is an int
        index into `obs.goal_pos` and may be traced.
    """
    mode = config.mode

    def init(key: jax.Array, obs, true_goal: jax.typing.ArrayLike) -> UserState:
        dtype = jnp.asarray(obs.gripper_pos).dtype
        if mode == "biased" and config.bias_toward_user:
            back = _unit(jnp.asarray(obs.gripper_pos) - _true_goal_pos(obs, true_goal)).astype(dtype)
            offset = _sector_sample(key, config.bias, config.bias_spread, back, dtype)
        elif mode == "biased":
            offset = _disc_sample(key, config.bias, dtype)
        else:
            offset = jnp.zeros((2,), dtype)
        return UserState(
            offset=offset,
            prev_action=jnp.zeros((2,), dtype),
            stopped=jnp.zeros((), bool),
        )

    def query(obs, true_goal: jax.typing.ArrayLike, state: UserState) -> jax.Array:
        goal_pos = _true_goal_pos(obs, true_goal)
        return goal_pos + state.offset if mode == "biased" else goal_pos

    def act_given(
        key: jax.Array, obs, true_goal: jax.typing.ArrayLike, state: UserState, sub_action: jax.Array
    ) -> tuple[jax.Array, UserState]:
        goal_pos = _true_goal_pos(obs, true_goal)
        dtype = state.prev_action.dtype
        stopped = state.stopped

        def clip(action):
            return clip_norm(action, config.max_speed).astype(dtype)

        if mode == "noisy":
            action = clip(_noisy_action(key, sub_action, config))
        elif mode == "straight":
            direction = goal_pos - jnp.asarray(obs.gripper_pos)
            action = clip(config.speed_scale * config.max_speed * _unit(direction))
        elif mode == "biased":
            action = clip(sub_action)
        elif mode == "laggy":
            key_noise, key_lag = jax.random.split(key)
            fresh = clip(_noisy_action(key_noise, sub_action, config))
            repeat = jax.random.uniform(key_lag) < config.lag_prob
            # The stored action is already clipped; clipping it again could move it by
            # an ulp, and a repeat should be the very same command.
            action = jnp.where(repeat, state.prev_action, fresh)
        elif mode == "noop":
            key_noise, key_switch = jax.random.split(key)
            u = jax.random.uniform(key_switch)
            stopped = jnp.where(state.stopped, u >= config.p_resume, u < config.p_stop)
            fresh = clip(_noisy_action(key_noise, sub_action, config))
            action = jnp.where(stopped, jnp.zeros_like(fresh), fresh)
        else:  # unreachable: UserConfig validates the mode
            raise ValueError(f"unknown mode {mode!r}")
        return action, state.replace(prev_action=action, stopped=stopped)

    def act(
        key: jax.Array, obs, true_goal: jax.typing.ArrayLike, state: UserState
    ) -> tuple[jax.Array, UserState]:
        if mode == "straight":  # needs no sub-policy
            return act_given(key, obs, true_goal, state, jnp.zeros((2,), state.prev_action.dtype))
        return act_given(key, obs, true_goal, state, subpolicy(obs, query(obs, true_goal, state)))

    return User(init=init, act=act, query=query, act_given=act_given)


def make_user_switch(
    configs: Sequence[UserConfig], subpolicy: SubPolicy
) -> Callable[[jax.typing.ArrayLike], User]:
    """Users of several modes behind one traced index, through `lax.switch`.

    `make_user_switch(configs, subpolicy)(index)` behaves as `make_user(configs[index],
    subpolicy)` (index clamped to [0, len(configs) - 1]) but `index` may be traced, so one
    compiled program, vmapped over indices, evaluates every mode. Under vmap `lax.switch`
    runs every branch and selects, so `act` evaluates the sub-policy once per config; a caller
    that calls `query` and then `act_given` evaluates it once (`arbitration.ArbitrationEnv`).

    Args:
        configs: one `UserConfig` per branch (modes may repeat with other numbers).
        subpolicy: as for `make_user`.

    Returns:
        A function from an int index to a `User`.
    """
    users = [make_user(c, subpolicy) for c in configs]
    inits = [u.init for u in users]
    acts = [u.act for u in users]
    queries = [u.query for u in users]
    givens = [u.act_given for u in users]

    def select(index: jax.typing.ArrayLike) -> User:
        def init(key, obs, true_goal):
            return jax.lax.switch(index, inits, key, obs, true_goal)

        def act(key, obs, true_goal, state):
            return jax.lax.switch(index, acts, key, obs, true_goal, state)

        def query(obs, true_goal, state):
            return jax.lax.switch(index, queries, obs, true_goal, state)

        def act_given(key, obs, true_goal, state, sub_action):
            return jax.lax.switch(index, givens, key, obs, true_goal, state, sub_action)

        return User(init=init, act=act, query=query, act_given=act_given)

    return select


def recorded_action(actions: jax.typing.ArrayLike, length: jax.typing.ArrayLike,
                    t: jax.typing.ArrayLike) -> jax.Array:
    """The recorded human: a^H_t = actions[min(t, length - 1)].

    Open-loop replay of a person's recorded actions by time step; past the end of the
    recording (a rollout under another assistance method may take longer) the person keeps
    their last action, as a held key or stick would.

    Args:
        actions: the recorded actions, (H, 2), normalised by the top speed, padded to H.
        length: recorded steps, >= 1 (may be traced).
        t: time step (may be traced).

    Returns:
        (2,) the action at step t.
    """
    actions = jnp.asarray(actions)
    index = jnp.clip(jnp.asarray(t), 0, jnp.maximum(jnp.asarray(length), 1) - 1)
    return actions[jnp.minimum(index, actions.shape[0] - 1)]
