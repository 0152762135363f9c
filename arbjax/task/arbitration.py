"""The arbitration task of the paper (Sec. III, IV-F): state s_t, networks, pretraining, reward.

`ArbitrationEnv` wraps `BaxterReach` with the robot sub-policies, Dragan-Srinivasa intent
scores and a simulated user, and exposes the DDPG protocol of `arbjax.ddpg`: its observation is
the paper's s_t and its action the arbitrated action a^S, both normalised by the top speed.

    s_t = [a^H, a^R_1..G, b_1..G, gripper position, distances to the goals, to the obstacle]

(17 numbers for G = 3). `relabel` is the paper's Algorithm 2 computed in hindsight for a whole
episode at once, once its true goal g* is known:

    R_agree = -||a^H - a^S||^2          where the FVMM of (a^R, b) is multimodal,
            = -||a^R_{g*} - a^S||^2      where it is unimodal,
    R_speed = -| ||a^H|| - ||a^S|| |,    r = R_agree + c R_speed + R_env,

with the environment-reward ablation r = R_env selected by a traced flag, so both variants
train in one compiled program. The paper weighs R_speed by c = 1 (`speed_reward_weight`).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from arbjax import ddpg, vonmises
from arbjax import env as env_lib
from arbjax.subpolicy import SubPolicy
from arbjax.task import authority, intent, users
from arbjax.task import state as s_t
from arbjax.task.arbitration_networks import (  # noqa: F401 - the networks are part of the task's API
    ACTOR_INPUTS,
    ACTOR_OUTPUTS,
    Head,
    actor_for,
    critic_for,
    make_networks,
)
from arbjax.task.arbitration_networks import Actor as Actor
from arbjax.task.arbitration_networks import Critic as Critic
from arbjax.task.arbitration_networks import head_features as head_features
from arbjax.task.arbitration_networks import make_actor as make_actor
from arbjax.task.state import pack as state_vector

# Simulated users the agent trains with (one drawn per episode) and is evaluated on.
TRAIN_USERS = ("noisy_0.5", "noisy_1.0", "straight", "biased")
EVAL_USERS = ("noisy_0.5", "noisy_1.0", "straight", "biased", "laggy", "noop")
VARIANTS = ("combined", "env")  # reward variants: R_agree + R_speed + R_env, and R_env only


USER_SETS = ("paper", "legacy")  # "legacy": the other readings of Sec. IV-E (ablation)


def user_config(name: str, max_speed: float, user_set: str = "paper") -> users.UserConfig:
    """The simulated user of a Table 1 row name (plus the extra users of this project).

    `user_set` "paper" reads Sec. IV-E against Table 1's Direct control rows: the noise of the
    Noisy users ("noise size" 0.5 and 1.0) is uniform in +-size times the top speed per axis,
    which lengthens Direct control's path by 1.14x and 1.52x the Straight user's (the paper's
    59.12 and 71.16 cm against 49.19: 1.20x and 1.45x); Gaussian noise of that std (the
    "legacy" reading) gives 1.34x and 2.14x and collides in 17% of Noisy 1.0's episodes, where
    the paper's collided in 0 of 15 (docs/results.md's table of readings). The Biased user perceives the goal up to 8 cm short of where it is, toward
    the gripper's start (`arbjax.task.users`); "legacy": 8 cm in any direction.
    """
    if user_set not in USER_SETS:
        raise ValueError(f"user set {user_set!r}: choose from {USER_SETS}")
    noise_kind = "uniform" if user_set == "paper" else "gaussian"
    table = {
        "noisy_0.5": users.UserConfig(mode="noisy", noise=0.5, keep_speed=True, max_speed=max_speed,
                                      noise_kind=noise_kind),
        "noisy_1.0": users.UserConfig(mode="noisy", noise=1.0, keep_speed=True, max_speed=max_speed,
                                      noise_kind=noise_kind),
        "straight": users.UserConfig(mode="straight", max_speed=max_speed),
        "biased": users.UserConfig(mode="biased", bias=0.08, noise=0.0, max_speed=max_speed,
                                   bias_toward_user=user_set == "paper"),
        "laggy": users.UserConfig(mode="laggy", noise=0.5, lag_prob=0.5, keep_speed=True, max_speed=max_speed,
                                  noise_kind=noise_kind),
        "noop": users.UserConfig(mode="noop", noise=0.5, keep_speed=True, max_speed=max_speed,
                                 noise_kind=noise_kind),
    }
    if name not in table:
        raise ValueError(f"unknown user {name!r}; choose from {tuple(table)}")
    return table[name]


@struct.dataclass
class ArbState:
    """State of the arbitration task (DDPG protocol: obs, reward, done, info, metrics)."""

    base: env_lib.State  # the BaxterReach state
    user_state: users.UserState
    intent_state: intent.IntentState
    user_index: jax.Array  # () int32, which simulated user drives this episode
    user_action: jax.Array  # (2,) a^H_t, normalised
    sub_actions: jax.Array  # (G, 2) a^R_{t,g}, normalised
    scores: jax.Array  # (G,) b_{t,g}
    unsteadiness: jax.Array  # () u_t, the user's unsteadiness (`arbjax.task.state`); 0 without memory
    key: jax.Array
    obs: jax.Array  # (observation_size,) s_t
    reward: jax.Array  # () R_env of the last step
    done: jax.Array  # ()
    info: dict[str, Any]
    metrics: dict[str, jax.Array]


class ArbitrationEnv:
    """BaxterReach + sub-policies + intent + simulated user, with s_t as observation.

    The action is a^S, normalised: the gripper moves with velocity `max_speed * a^S` (norm
    clipped to `max_speed`). One simulated user of `user_names` is drawn per episode, or
    fixed with `reset_with_user`. With `unsteadiness_memory` lam in (0, 1), s_t ends with the
    user's unsteadiness u_t (`arbjax.task.state`); 0 (the paper's s_t) leaves it out. `rule`: what
    a "residual" actor refines (`authority.Rule`). `speed_reward_weight`: c of the reward.
    """

    def __init__(self, env: env_lib.BaxterReach, subpolicy: SubPolicy,
                 user_names: tuple[str, ...] = TRAIN_USERS,
                 intent_config: intent.IntentConfig | None = None,
                 vonmises_config: vonmises.VonMisesConfig | None = None,
                 user_set: str = "paper", actor_input: str = "paper", actor_output: str = "action",
                 unsteadiness_memory: float = 0.0, rule: authority.Rule | None = None,
                 speed_reward_weight: float = 1.0):
        if actor_input not in ACTOR_INPUTS:
            raise ValueError(f"actor_input={actor_input!r}: choose from {ACTOR_INPUTS}")
        if actor_output not in ACTOR_OUTPUTS:
            raise ValueError(f"actor_output={actor_output!r}: choose from {ACTOR_OUTPUTS}")
        if not 0.0 <= unsteadiness_memory < 1.0:
            raise ValueError(f"unsteadiness_memory={unsteadiness_memory!r}: in [0, 1) (0: s_t without it)")
        self.env = env
        self.speed_reward_weight = float(speed_reward_weight)
        self.unsteadiness_memory = float(unsteadiness_memory)
        self.rule = rule
        self.subpolicy = subpolicy
        self.user_names = tuple(user_names)
        self.user_set = user_set
        self.actor_input = actor_input  # which actor (`actor_for`); s_t is the same either way
        self.actor_output = actor_output
        self.max_speed = env.config.max_speed
        self.intent_config = intent.default_config() if intent_config is None else intent_config
        self.vonmises_config = vonmises.default_config() if vonmises_config is None else vonmises_config
        self._users = users.make_user_switch(
            [user_config(n, self.max_speed, user_set) for n in self.user_names], subpolicy)

    @property
    def num_goals(self) -> int:
        return self.env.config.num_goals

    @property
    def memory(self) -> bool:
        """Whether s_t ends with the user's unsteadiness."""
        return self.unsteadiness_memory > 0.0

    @property
    def observation_size(self) -> int:
        return s_t.size(self.num_goals, self.memory)

    @property
    def action_size(self) -> int:
        return 2

    def _observe(self, base: env_lib.State, user_state, intent_state, user_index, key, previous=None,
                 unsteadiness=None):
        # One batched sub-policy pass for the G goals and the user's own query (the goal the
        # user steers for, or a biased user's misperceived one), not a second network pass.
        user, true_goal = self._users(user_index), base.info["true_goal"]
        queried = jnp.concatenate([base.obs.goal_pos, user.query(base.obs, true_goal, user_state)[None]])
        every = self.subpolicy.at(base.obs, queried)
        sub = every[:-1] / self.max_speed
        scores = intent.scores(intent_state, self.intent_config)
        a_h, user_state = user.act_given(key, base.obs, true_goal, user_state, every[-1])
        a_h = a_h / self.max_speed
        vec, u = self.observe_user(base.obs, a_h, sub, scores, previous, unsteadiness)
        return a_h, sub, scores, user_state, vec, u

    def observe_user(self, obs: env_lib.Observation, user_action: jax.Array, sub_actions: jax.Array,
                     scores: jax.Array, previous: jax.Array | None = None, unsteadiness: jax.Array | None = None,
                     first: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
        """(s_t, u_t) once the user's command a^H_t is known, whoever the user is (a simulated
        one here, a person in `arbjax.teleop.core`). `previous`, `unsteadiness`: a^H_{t-1} and
        u_{t-1}, None at an episode's first command; `first` (traced bool): the first command
        all the same. u_t is 0 at the first command, and always without memory."""
        u = jnp.zeros((), jnp.float32)
        if self.memory and previous is not None:
            u = s_t.next_unsteadiness(unsteadiness, previous, user_action, self.unsteadiness_memory)
            if first is not None:
                u = jnp.where(first, 0.0, u)
        vec = state_vector(user_action, sub_actions, scores, obs, self.env.config, u if self.memory else None)
        return vec, u

    def actor(self):
        """The actor module of this task's `actor_input`, `actor_output`, s_t and rule."""
        return actor_for(self)

    def relabel(self, variant: jax.Array):
        """This task's Algorithm 2 in hindsight (`make_relabel`)."""
        return make_relabel(self.vonmises_config, variant, self.speed_reward_weight)

    def step_reward(self, next_state: ArbState, combined: jax.typing.ArrayLike) -> tuple[jax.Array, dict[str, jax.Array]]:
        """r_t of the step that returned `next_state`: Algorithm 2 for one step, equal to
        `relabel` of that step's row of the episode buffer (`info["extras"]`: a^H_t, a^R_t, b_t of
        s_t, the executed a^S_t and g*). `combined` (traced): 1 for R_agree + R_speed + R_env, 0
        for R_env alone. Returns (reward (), terms: `r_env`, `r_agree_speed`, `decision_point`)."""
        ex = next_state.info["extras"]
        multimodal = vonmises.is_decision_point(ex["sub_actions"], ex["scores"], self.vonmises_config)
        agree = agreement_reward(ex["user_action"], ex["sub_actions"], ex["scores"], ex["executed_action"],
                                 ex["true_goal"], multimodal, self.speed_reward_weight)
        reward = next_state.reward + jnp.asarray(combined, jnp.float32) * agree
        return reward, {"r_env": next_state.reward, "r_agree_speed": agree, "decision_point": multimodal}

    def reset(self, key: jax.Array) -> ArbState:
        key_user, key = jax.random.split(key)
        index = jax.random.randint(key_user, (), 0, len(self.user_names))
        return self.reset_with_user(key, index)

    def reset_with_user(self, key: jax.Array, user_index: jax.Array) -> ArbState:
        key_env, key_init, key_act, key = jax.random.split(key, 4)
        base = self.env.reset(key_env)
        return self.reset_from(base, user_index, key_init, key_act, key)

    def reset_from(self, base: env_lib.State, user_index, key_init, key_act, key) -> ArbState:
        user_index = jnp.asarray(user_index, jnp.int32)
        user_state = self._users(user_index).init(key_init, base.obs, base.info["true_goal"])
        intent_state = intent.init(base.obs.goal_pos, base.obs.gripper_pos, self.intent_config,
                                   obstacle=(base.obs.obstacle_pos, base.obs.obstacle_radius))
        a_h, sub, scores, user_state, vec, u = self._observe(base, user_state, intent_state, user_index, key_act)
        zero = jnp.zeros((), jnp.float32)
        return ArbState(
            base=base, user_state=user_state, intent_state=intent_state, user_index=user_index,
            user_action=a_h, sub_actions=sub, scores=scores, unsteadiness=u, key=key, obs=vec, reward=zero, done=zero,
            info=self._info(base, a_h, sub, scores, jnp.zeros(2, jnp.float32), user_index),
            metrics=self._metrics(base.metrics, zero, jnp.zeros(2), a_h, sub, scores))

    def _info(self, base, a_h, sub, scores, a_s, user_index):
        return {
            "terminated": base.info["terminated"],
            "truncated": base.info["truncated"],
            # What Algorithm 2 needs about step t, handed to `relabel` through the episode
            # buffer (the DDPG stores `info["extras"]` of the state *after* the step).
            "extras": {"user_action": a_h, "sub_actions": sub, "scores": scores, "executed_action": a_s,
                       "true_goal": base.info["true_goal"], "user_index": user_index},
        }

    def _metrics(self, env_metrics, travel, a_s, a_h, sub, scores):
        predicted = sub[jnp.argmax(scores, axis=-1)]
        return {
            **env_metrics,
            "travel": travel,
            "dist_to_human": jnp.linalg.norm(a_s - a_h, axis=-1),
            "dist_to_predicted": jnp.linalg.norm(a_s - predicted, axis=-1),
        }

    def step(self, state: ArbState, action: jax.Array) -> ArbState:
        base, intent_state, a_s = advance(self.env, self.intent_config, state.base, state.intent_state,
                                          state.user_action, action)
        travel = jnp.linalg.norm(base.obs.gripper_pos - state.base.obs.gripper_pos, axis=-1)
        key_act, key = jax.random.split(state.key)
        a_h, sub, scores, user_state, vec, u = self._observe(base, state.user_state, intent_state,
                                                             state.user_index, key_act, state.user_action,
                                                             state.unsteadiness)
        info = self._info(base, state.user_action, state.sub_actions, state.scores, a_s, state.user_index)
        metrics = self._metrics(base.metrics, travel, a_s, state.user_action, state.sub_actions, state.scores)
        return state.replace(
            base=base, user_state=user_state, intent_state=intent_state, user_action=a_h,
            sub_actions=sub, scores=scores, unsteadiness=u, key=key, obs=vec, reward=base.reward, done=base.done,
            info=info, metrics=metrics)


def advance(env: env_lib.BaxterReach, intent_config: intent.IntentConfig, base: env_lib.State,
            intent_state: intent.IntentState, user_action: jax.Array, command: jax.Array):
    """The step of the task with a human in the loop, whoever the human is (a simulated user in
    `ArbitrationEnv.step`, a person in `arbjax.teleop.core`): the arm moves with velocity
    max_speed * a^S, a^S the command with non-finite parts 0 and its norm clipped to 1, and the
    predictor reads the user's command a^H_t (normalised) as a displacement.

    Returns (the env's next state, the predictor's next state, a^S).
    """
    a_s = users.unit_command(command)
    base = env.step_unit(base, command)
    user_step = env.config.dt * env.config.max_speed * user_action
    return base, intent.update_step(intent_state, base.obs.gripper_pos, user_step, intent_config), a_s


def agreement_reward(user_action, sub_actions, scores, executed_action, true_goal, multimodal,
                     speed_weight: float = 1.0):
    """R_agree + c R_speed of Algorithm 2 for one step (normalised actions).

    Args:
      user_action: a^H (2,); sub_actions: a^R (G, 2); scores: b (G,) (unused here, the
      verdict is passed in); executed_action: a^S (2,); true_goal: g* index;
      multimodal: the FVMM verdict (bool); speed_weight: c (a Python number; the paper's 1
      adds no product to the program).
    """
    del scores
    target = jnp.where(multimodal, user_action, sub_actions[true_goal])
    r_agree = -jnp.sum((target - executed_action) ** 2)
    r_speed = -jnp.abs(jnp.linalg.norm(user_action) - jnp.linalg.norm(executed_action))
    return r_agree + (r_speed if speed_weight == 1.0 else speed_weight * r_speed)


def make_relabel(vonmises_config: vonmises.VonMisesConfig, variant: jax.Array, speed_weight: float = 1.0):
    """Hindsight relabelling (Algorithm 1, after the episode): r_t for a whole episode.

    `variant` (traced): 0 for the combined reward R_agree + c R_speed + R_env, 1 for R_env only;
    `speed_weight`: c. The true goal is read from the episode's own record (known once the
    episode is over).
    """

    def relabel(episode: ddpg.Transition, final_state) -> jax.Array:
        del final_state
        ex = episode.extras
        multimodal = vonmises.is_decision_point(ex["sub_actions"], ex["scores"], vonmises_config)
        agree = jax.vmap(functools.partial(agreement_reward, speed_weight=speed_weight))(
            ex["user_action"], ex["sub_actions"], ex["scores"], ex["executed_action"], ex["true_goal"], multimodal)
        combined = jnp.asarray(variant == 0, jnp.float32)
        return episode.reward + combined * agree

    return relabel


def predicted_action(obs_vec: jax.Array, num_goals: int) -> jax.Array:
    """a^R of the highest-score goal, read off s_t (normalised)."""
    parts = s_t.unpack(obs_vec, num_goals)
    sub, idx = parts.sub_actions, jnp.argmax(parts.scores, -1)
    return jnp.take_along_axis(sub, idx[..., None, None], axis=-2)[..., 0, :]
