"""What a run is: its config (`TrainConfig`, the presets) and the compiled programs it builds.

`Program(config)` loads the run's scene and sub-policy and builds the per-seed training
program (`arbitration.make_trainer`), vmapped and sharded over seeds x reward variants. The
command line (`arbjax.train`), the evaluation (`arbjax.evaluate`) and the teleoperation page
(`arbjax.teleop`) all rebuild a run's task from its config this way; the run folder's files
are `arbjax.run`'.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any

import jax
import jax.numpy as jnp

from arbjax import ddpg as ddpg_lib
from arbjax import env as env_lib
from arbjax import sharding, subpolicy, vonmises
from arbjax._validate import Fields
from arbjax.errors import UsageError
from arbjax.task import arbitration, authority
from arbjax.task import intent as intent_lib

# The DDPGConfig fields a run's command line sets, and their flags. The others are the task's:
# the episode length is the scene's, and the networks are the paper's (`arbitration.make_networks`).
DDPG_FLAGS = {"num_episodes": "--episodes", "warmup_episodes": "--warmup-episodes",
              "actor_delay_episodes": "--actor-delay-episodes", "updates_per_step": "--updates-per-step",
              "batch_size": "--batch-size", "buffer_size": "--buffer-size", "actor_lr": "--actor-lr",
              "critic_lr": "--critic-lr", "gamma": "--gamma", "tau": "--tau",
              "exploration_noise": "--exploration-noise", "unroll": "--unroll"}


def _as_flags(message: str) -> str:
    """DDPGConfig's "DDPGConfig.actor_lr=...: ..." as "--actor-lr=...: ..."."""
    def flag(m):
        return DDPG_FLAGS.get(m.group(1), "ddpg." + m.group(1))
    message = re.sub(r"DDPGConfig\.(\w+)", flag, message)
    return re.sub(r"(?<![-\w])(" + "|".join(DDPG_FLAGS) + r")=", lambda m: DDPG_FLAGS[m.group(1)] + "=", message)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything a run depends on (written to `config.json` of the run)."""

    preset: str = "cpu"
    seeds: int = 2
    variants: tuple[str, ...] = arbitration.VARIANTS
    chunk: int = 10  # episodes per compiled call (progress, metrics and checkpoints between)
    # DDPG (Algorithm 1): the task's defaults (`arbitration.default_ddpg_config`), smaller for 2 CPU
    # cores. Its flags are its field names (`DDPG_FLAGS`); its episode length is the scene's.
    ddpg: ddpg_lib.DDPGConfig = arbitration.default_ddpg_config(env_lib.EnvConfig().episode_length).replace(
        num_episodes=100, batch_size=64, buffer_size=20_000)
    pretrain_episodes: int = 16
    pretrain_steps: int = 800
    eval_episodes: int = 20
    seed: int = 0
    subpolicy: str | None = None  # checkpoint directory; None: the one shipped for the scene
    # The task (docs/results.md's ablation turns these back one at a time):
    scene: str = "paper"  # arbjax.env.SCENES: "paper", or "tall" (the earlier 50 cm obstacle)
    episode_end: str = "any_object"  # arbjax.env.EPISODE_ENDS: "any_object", or "true_goal" (earlier)
    wrong_object_reward: float = 0.0  # R_env of a grasp of another object than the true goal
    intent_beta: float = intent_lib.IntentConfig().beta  # Dragan-Srinivasa temperature (1/m)
    intent_evidence: str = "user"  # arbjax.intent.EVIDENCE: the user's commands, or "path" (earlier)
    # arbjax.intent.COSTS: "euclidean", the cost-to-go in a straight line, or around the obstacle
    intent_cost: str = "euclidean"
    decision_test: str = "peak"  # arbjax.vonmises.METHODS: the paper's peak rule, or "prominence"
    peak_threshold: float = vonmises.VonMisesConfig().peak_threshold  # the peak rule's threshold
    user_set: str = "paper"  # arbitration.USER_SETS: "paper", or "legacy" (Biased offset any way)
    # Beyond the paper: "scores", the actor's layers after the frozen head also read the goal
    # scores; "decision", the scores and the decision-point verdict; "state", all of s_t
    # (arbitration.make_actor).
    actor_input: str = "paper"
    # The simulated users training draws from, one per episode: the four of Table 1 (one model
    # for every user), or one of them for a model of that user alone (the paper leaves open
    # which its protocol had). Evaluation always covers every user.
    train_users: tuple[str, ...] = arbitration.TRAIN_USERS
    # Beyond the paper (`--preset beyond`): "authority", the actor outputs the robot's authority w
    # and a^S = w a^R_pred + (1 - w) a^H (arbitration_networks.Actor); what pretraining imitates
    # (arbjax.task.authority.TARGETS: "robot", the paper's full robot authority, "blend", Linear
    # blending's, "lead", the robot leading where the sub-policies agree within lead_angle degrees).
    actor_output: str = "action"
    pretrain_target: str = "robot"
    lead_angle: float = 30.0

    def replace(self, **kw: Any) -> TrainConfig:
        return dataclasses.replace(self, **kw)

    def validate(self) -> TrainConfig:
        check = Fields(self, "--", error=UsageError, flags={"ddpg": "ddpg"})
        if not isinstance(self.ddpg, ddpg_lib.DDPGConfig):
            check.fail("ddpg", "must be a DDPGConfig")
        check.integer("seeds", "chunk", "pretrain_episodes", "pretrain_steps", "eval_episodes", low=1)
        try:  # DDPGConfig names its own field; the user set the flag
            self.ddpg.validate()
        except ValueError as err:
            raise UsageError(_as_flags(str(err))) from None
        episode_length = env_lib.scene_config(self.scene).episode_length if self.scene in env_lib.SCENES else None
        if episode_length is not None and self.ddpg.episode_length != episode_length:
            raise UsageError(f"ddpg.episode_length={self.ddpg.episode_length!r}: must be the scene's, {episode_length}")
        if self.ddpg.num_episodes % self.chunk:
            check.fail("chunk", f"must divide --episodes={self.ddpg.num_episodes}")
        check.names("variants", arbitration.VARIANTS, "variant")
        check.choice("scene", env_lib.SCENES)
        check.choice("episode_end", env_lib.EPISODE_ENDS)
        check.choice("actor_input", arbitration.ACTOR_INPUTS)
        check.choice("actor_output", arbitration.ACTOR_OUTPUTS)
        check.choice("pretrain_target", authority.TARGETS)
        check.number("lead_angle", low=0, open_low=True, scalar=True)
        check.names("train_users", arbitration.EVAL_USERS, "user")
        check.choice("user_set", arbitration.USER_SETS)
        check.choice("decision_test", vonmises.METHODS)
        check.choice("intent_cost", intent_lib.COSTS)
        check.choice("intent_evidence", intent_lib.EVIDENCE)
        check.number("intent_beta", low=0, scalar=True)
        check.number("wrong_object_reward", scalar=True)
        check.number("peak_threshold", low=0, high=1, scalar=True)
        check.choice("preset", PRESETS)
        return self

    def differences(self, other: TrainConfig) -> dict[str, tuple[Any, Any]]:
        """{option: (this value, the other's)} for every option the two configs set apart;
        DDPG's by their flag names."""
        mine, theirs = self.flat(), other.flat()
        return {k: (mine[k], theirs.get(k)) for k in mine if mine[k] != theirs.get(k)}

    def flat(self) -> dict[str, Any]:
        """The options as one flat dict, by field name; DDPG's by their flag's ("episodes", ...)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "ddpg"}
        for f in dataclasses.fields(self.ddpg):
            name = DDPG_FLAGS[f.name].lstrip("-").replace("-", "_") if f.name in DDPG_FLAGS else "ddpg." + f.name
            out[name] = getattr(self.ddpg, f.name)
        return out

    def env_config(self) -> env_lib.EnvConfig:
        """The run's environment: its scene, ending rule and reward for a wrong object."""
        return env_lib.scene_config(self.scene, self.episode_end).replace(
            reward_wrong_goal=float(self.wrong_object_reward))

    def pretrain_config(self) -> arbitration.PretrainConfig:
        return arbitration.PretrainConfig(episodes=self.pretrain_episodes, head_steps=self.pretrain_steps,
                                          actor_steps=self.pretrain_steps, target=self.pretrain_target,
                                          lead_angle=float(self.lead_angle))


PRESETS = {
    "cpu": TrainConfig(),
    "paper": TrainConfig(preset="paper", seeds=12, chunk=20, ddpg=TrainConfig().ddpg.replace(
                             num_episodes=200, batch_size=128, buffer_size=50_000),
                         pretrain_episodes=64, pretrain_steps=2000, eval_episodes=100),
}
# Beyond the paper (docs/results.md, "Beyond the paper: better than blending"): the paper preset
# with an actor that outputs the robot's authority, reads the goal scores, is pretrained toward
# the robot leading where the sub-policies agree within 30 degrees (Linear blending's authority
# elsewhere), and is refined by DDPG at a third of the paper's actor learning rate; chosen on
# validation episodes by docs/beyond_sweep.py.
PRESETS["beyond"] = PRESETS["paper"].replace(
    preset="beyond", actor_input="scores", actor_output="authority", pretrain_target="lead", lead_angle=30.0,
    ddpg=PRESETS["paper"].ddpg.replace(actor_lr=3e-4))


class Program:
    """The compiled training program for one run config (built once, called per chunk)."""

    def __init__(self, config: TrainConfig, devices: int | None = None):
        self.config = config
        self.env = env_lib.BaxterReach(config.env_config())
        self.policy = subpolicy.load(config.subpolicy, self.env.config)
        self.arb_env = self.arbitration_env(config.train_users)
        self.trainer = arbitration.make_trainer(self.arb_env, config.ddpg, config.pretrain_config())
        variants = jnp.asarray([arbitration.VARIANTS.index(v) for v in config.variants], jnp.int32)
        # Programs: variant-major, seeds inner; the same seed keys for both variants so the
        # variants differ only in their reward.
        self.variant_ids = jnp.repeat(variants, config.seeds)
        self.seed_ids = jnp.tile(jnp.arange(config.seeds), len(config.variants))
        # Programs are sharded over a one-axis device mesh (padded to a multiple of the device
        # count); on one device this is plain jit(vmap).
        self.mesh = sharding.make_mesh(devices)
        self.init = sharding.sharded_vmap(self.trainer.init, self.mesh)
        chunk = config.chunk
        self.run_chunk = sharding.sharded_vmap(lambda s, v: self.trainer.run_episodes(s, v, chunk), self.mesh,
                                               compiler_options=sharding.LOOP_COMPILER_OPTIONS)
        self._state_shape = None

    def arbitration_env(self, user_names: tuple[str, ...]) -> arbitration.ArbitrationEnv:
        """The run's task (scene, sub-policy, intent, user set) with these users."""
        c = self.env.config
        return arbitration.ArbitrationEnv(
            self.env, self.policy, user_names=user_names, user_set=self.config.user_set,
            actor_input=self.config.actor_input, actor_output=self.config.actor_output,
            vonmises_config=vonmises.VonMisesConfig(method=self.config.decision_test,
                                                    peak_threshold=float(self.config.peak_threshold)),
            intent_config=intent_lib.IntentConfig(evidence=self.config.intent_evidence, cost=self.config.intent_cost,
                                                  beta=float(self.config.intent_beta),
                                                  max_speed=c.max_speed, dt=c.dt))

    def keys(self) -> jax.Array:
        base = jax.random.PRNGKey(self.config.seed)
        return jax.vmap(lambda i: jax.random.fold_in(base, i))(self.seed_ids)

    def initial_state(self):
        return self.init(self.keys(), self.variant_ids)

    def state_shape(self):
        """The training state's shapes and dtypes (traced once, then kept)."""
        if self._state_shape is None:
            self._state_shape = jax.eval_shape(self.init, self.keys(), self.variant_ids)
        return self._state_shape
