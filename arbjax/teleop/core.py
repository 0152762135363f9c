"""The human-in-the-loop step: the arbitration task with a person's action instead of a simulated user.

`ArbitrationEnv` draws a^H from a simulated user inside its step; here a^H comes from outside
(a browser, a recording), so the pieces are the same but the user is an argument:

    s_t  = [a^H_t, a^R_{t,1..G}, b_{t,1..G}, gripper position, goal and obstacle distances]
    a^S_t = Combined / Environment-reward actor(s_t), a^H_t (Direct), or
            alpha a^R_pred + (1 - alpha) a^H_t (Linear blending): `methods.method_action`
    x_{t+1} = BaxterReach.step(x_t, max_speed * a^S_t),  b_{t+1} = intent update (`intent.update_step`)

with a^R and b of the state carried in `TeleopState`, so each state's sub-policies, scores and
decision-point verdict are computed once. The step is pure: the server jits it once and calls
it per tick, and `arbjax.evaluate --recorded` scans it over recorded human actions.
`tests/test_teleop.py` holds it equal to `ArbitrationEnv` + `evaluate.make_rollout`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from arbjax import env as env_lib
from arbjax import vonmises
from arbjax.robot import kinematics
from arbjax.task import arbitration, intent, users
from arbjax.task.methods import METHODS, method_action

DENSITY_ANGLES = 64  # directions of the FVMM density sent to the page's polar plot


@struct.dataclass
class TeleopState:
    """The task's state between two ticks."""

    base: env_lib.State  # the BaxterReach state
    intent_state: intent.IntentState
    sub_actions: jax.Array  # (G, 2) a^R at this state, normalised by max_speed
    scores: jax.Array  # (G,) b at this state
    multimodal: jax.Array  # () bool, the FVMM decision-point verdict at this state
    user_action: jax.Array  # (2,) the last a^H (zero before the first), for the unsteadiness
    unsteadiness: jax.Array  # () u before this tick (`arbjax.task.state`); 0 without memory

    @property
    def done(self) -> jax.Array:
        return self.base.done


class HumanInTheLoop(NamedTuple):
    """(reset, reset_to, step, view) of the human-in-the-loop task; every function pure.

    Attributes:
      reset: `reset(key, true_goal) -> TeleopState`, a fresh scene from `key`.
      reset_to: `reset_to(scene, true_goal) -> TeleopState`.
      step: `step(actor_params, state, human_action, method) -> (TeleopState, record)`.
        `actor_params`: the Combined and Environment-reward actors stacked on a leading axis
        of 2; `human_action` (2,) normalised (non-finite parts count as 0, the norm is
        clipped to 1); `method`: index into `methods.METHODS`. `record`: what happened at
        this step (`STEP_FIELDS`).
      view: `view(state) -> dict` of what the page draws (arm capsules, FVMM density).
    """

    reset: Callable[[jax.Array, jax.typing.ArrayLike], TeleopState]
    reset_to: Callable[[env_lib.Scene, jax.typing.ArrayLike], TeleopState]
    step: Callable[[Any, TeleopState, jax.typing.ArrayLike, jax.typing.ArrayLike], tuple[TeleopState, dict]]
    view: Callable[[TeleopState], dict]


STEP_FIELDS = ("user_action", "executed_action", "sub_actions", "scores", "multimodal", "predicted_goal",
               "dist_to_human", "dist_to_predicted", "collision", "boundary", "goal_reached", "reward",
               "done", "terminated", "truncated", "gripper_pos", "qpos")


def make(task: arbitration.ArbitrationEnv) -> HumanInTheLoop:
    """Builds the functions of a run's task (`arbjax.load_run(...).task()`) with a person in
    the loop: its environment, sub-policy, predictor, decision-point test, actor and s_t, all
    read off `task`, so every option of the task holds here as in its training.
    """
    env, policy = task.env, task.subpolicy
    intent_config, vonmises_config = task.intent_config, task.vonmises_config
    actor = task.actor()
    g = env.config.num_goals
    max_speed = env.config.max_speed

    def observe(base, intent_state) -> TeleopState:
        sub = policy.all_goals(base.obs) / max_speed
        scores = intent.scores(intent_state, intent_config)
        return TeleopState(base=base, intent_state=intent_state, sub_actions=sub, scores=scores,
                           multimodal=vonmises.is_decision_point(sub, scores, vonmises_config),
                           user_action=jnp.zeros(2, jnp.float32), unsteadiness=jnp.zeros((), jnp.float32))

    def reset_to(scene, true_goal):
        base = env.reset_to(scene, jnp.asarray(true_goal, jnp.int32))
        return observe(base, intent.init(base.obs.goal_pos, base.obs.gripper_pos, intent_config,
                                         obstacle=(scene.obstacle_pos, scene.obstacle_radius)))

    def reset(key, true_goal):
        return reset_to(env.sample_scene(key), true_goal)

    def step(actor_params, state: TeleopState, human_action, method):
        a_h = users.unit_command(jnp.asarray(human_action, jnp.float32))
        method = jnp.asarray(method, jnp.int32)
        s_t, u = task.observe_user(state.base.obs, a_h, state.sub_actions, state.scores, state.user_action,
                                   state.unsteadiness, first=state.base.info["step"] == 0)
        params = jax.tree_util.tree_map(lambda x: x[jnp.clip(method, 0, 1)], actor_params)
        command = method_action(method, actor.apply(params, s_t), s_t, a_h, g)
        base, intent_state, a_s = arbitration.advance(env, intent_config, state.base, state.intent_state, a_h, command)
        nxt = observe(base, intent_state).replace(user_action=a_h, unsteadiness=u)
        predicted = jnp.argmax(state.scores)
        record = {
            "user_action": a_h,
            "executed_action": a_s,
            "sub_actions": state.sub_actions,
            "scores": state.scores,
            "multimodal": state.multimodal,
            "predicted_goal": predicted.astype(jnp.int32),
            "dist_to_human": jnp.linalg.norm(a_s - a_h),
            "dist_to_predicted": jnp.linalg.norm(a_s - state.sub_actions[predicted]),
            "collision": base.metrics["collision"],
            "boundary": base.metrics["boundary"],
            "goal_reached": base.metrics["goal_reached"],
            "reward": base.reward,
            "done": base.done,
            "terminated": base.info["terminated"],
            "truncated": base.info["truncated"],
            "gripper_pos": base.obs.gripper_pos,
            "qpos": base.data.qpos,
        }
        return nxt, record

    def view(state: TeleopState) -> dict:
        kin = kinematics.forward_kinematics(env.arm, state.base.data.qpos)
        mix = vonmises.from_subpolicies(state.sub_actions, state.scores, vonmises_config)
        return {
            "capsule_a": kin.capsule_a[:, :2],
            "capsule_b": kin.capsule_b[:, :2],
            "gripper_pos": state.base.obs.gripper_pos,
            "sub_actions": state.sub_actions,
            "scores": state.scores,
            "multimodal": state.multimodal,
            "density": vonmises.grid_density(mix, DENSITY_ANGLES),
        }

    return HumanInTheLoop(reset=reset, reset_to=reset_to, step=step, view=view)


def method_index(name: str) -> int:
    """Index of an assistance method name in `methods.METHODS`; ValueError naming it otherwise."""
    if name not in METHODS:
        raise ValueError(f"method {name!r}: choose from {METHODS}")
    return METHODS.index(name)
