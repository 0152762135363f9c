"""What a run is: its config (`TrainConfig`, the presets) and the compiled programs it builds.

`Program(config)` loads the run's scene and sub-policy and builds the per-seed training
program (`learning.make_trainer`), vmapped and sharded over seeds x reward variants. The
command line (`arbjax.train`), the evaluation (`arbjax.evaluate`) and the teleoperation page
(`arbjax.teleop`) all rebuild a run's task from its config this way; the run folder's files
are `arbjax.run`'.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any

import jax
import numpy as np

from arbjax import ddpg as ddpg_lib
from arbjax import env as env_lib
from arbjax import sharding, subpolicy, vonmises
from arbjax._validate import Fields
from arbjax.errors import UsageError
from arbjax.task import arbitration, authority, learning
from arbjax.task import intent as intent_lib

# The DDPGConfig fields a run's command line sets, and their flags. The others are the task's:
# the episode length is the scene's, and the networks are the paper's (`arbitration.make_networks`).
DDPG_FLAGS = {"num_episodes": "--episodes", "warmup_episodes": "--warmup-episodes",
              "actor_delay_episodes": "--actor-delay-episodes", "updates_per_step": "--updates-per-step",
              "batch_size": "--batch-size", "buffer_size": "--buffer-size", "actor_lr": "--actor-lr",
              "critic_lr": "--critic-lr", "gamma": "--gamma", "tau": "--tau",
              "exploration_noise": "--exploration-noise", "unroll": "--unroll"}


def option(default: Any, help: str, choices: Any = None, names: Any = None, task: bool = False) -> Any:
    """A `TrainConfig` field: its default, its flag's help, and, for a name among `choices` (or
    a comma-separated tuple of `names`), the values it takes; `TrainConfig.validate` checks those,
    and `arbjax.run.options` makes every command's flags from them. `task`: an option of the task
    itself (the scene, the reward, the predictor, the users), which `arbjax.diagnostics` also
    takes without a run."""
    return dataclasses.field(default=default, metadata={"help": help, "choices": choices, "names": names,
                                                         "task": task})


# The task's DDPG settings (Sec. IV-F), sized for 2 CPU cores (the paper preset trains longer on
# more); the rest are DDPGConfig's own. Its episode length is the scene's.
TASK_DDPG = ddpg_lib.DDPGConfig(
    episode_length=env_lib.EnvConfig().episode_length, num_episodes=100, warmup_episodes=5,
    actor_delay_episodes=10, buffer_size=20_000, batch_size=64, actor_lr=1e-3, gamma=0.95)
_PRETRAIN = learning.PretrainConfig()
# The most agents, episodes or steps a count may name: the programs index them with int32.
MAX_COUNT = 2**31 - 1


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything a run depends on (written to `config.json` of the run). Each field's default,
    help and choices are set here once (`option`); DDPG's flags are `DDPG_FLAGS`."""

    preset: str = option("cpu", "the preset this config started from (arbjax.run.program.PRESETS)")
    seeds: int = option(2, "independent agents per reward variant")
    variants: tuple[str, ...] = option(arbitration.VARIANTS, "reward variants: combined (R_agree + R_env), env",
                                       names=arbitration.VARIANTS)
    chunk: int = option(10, "episodes per compiled call (progress and metrics between; checkpoints as --checkpoint-interval allows)")
    ddpg: ddpg_lib.DDPGConfig = option(TASK_DDPG, "DDPG (Algorithm 1)")
    pretrain_episodes: int = option(_PRETRAIN.episodes, "rollouts whose states the pretraining imitates on")
    pretrain_steps: int = option(_PRETRAIN.head_steps, "pretraining steps of the head, then of the actor")
    eval_episodes: int = option(20, "evaluation episodes per user and seed (the sound protocol)")
    seed: int = option(0, "PRNG seed of the training")
    subpolicy: str | None = option(None, "sub-policy checkpoint folder (default: the one shipped for the scene)", task=True)
    # The task (docs/results.md's ablation turns these back one at a time):
    scene: str = option(env_lib.DEFAULT_SCENE, "the scene: paper, or tall (the earlier 50 cm obstacle)", env_lib.SCENES, task=True)
    episode_end: str = option(env_lib.DEFAULT_EPISODE_END, "an episode ends at any object's grasp, or the true goal's",
                              env_lib.EPISODE_ENDS, task=True)
    wrong_object_reward: float = option(0.0, "R_env of a grasp of another object than the true goal", task=True)
    collision_reward: float = option(env_lib.EnvConfig().reward_collision,
                                     "R_env per step in collision with the obstacle (the paper's -10)", task=True)
    speed_reward_weight: float = option(1.0, "Algorithm 2's weight c of R_speed in the combined reward "
                                        "R_agree + c R_speed + R_env (the paper's 1)", task=True)
    intent_beta: float = option(intent_lib.IntentConfig().beta, "Dragan-Srinivasa temperature beta (1/m)", task=True)
    intent_evidence: str = option("user", "intent evidence: the user's commands, or the executed path",
                                  intent_lib.EVIDENCE, task=True)
    intent_cost: str = option("euclidean", "intent cost-to-go: in a straight line, or around the obstacle",
                              intent_lib.COSTS, task=True)
    decision_test: str = option("peak", "decision-point test: the paper's peak rule, or prominence",
                                vonmises.METHODS, task=True)
    peak_threshold: float = option(vonmises.VonMisesConfig().peak_threshold, "the peak rule's threshold", task=True)
    user_set: str = option("paper", "simulated users: the paper's, or legacy (Biased offset any way)",
                           arbitration.USER_SETS, task=True)
    actor_input: str = option(arbitration.ACTOR_INPUTS[0], "what the actor's layers after the frozen head read: "
                              "paper; scores (the goal scores too); decision (the scores and the decision-point "
                              "verdict); state (all of s_t)", arbitration.ACTOR_INPUTS)
    train_users: tuple[str, ...] = option(
        arbitration.TRAIN_USERS, "simulated users training draws from, one per episode (evaluation covers every "
        "user): the four of Table 1, or one for a model of that user alone", names=arbitration.EVAL_USERS)
    # Beyond the paper (`--preset beyond`): what the actor outputs and what its pretraining imitates.
    actor_output: str = option(arbitration.ACTOR_OUTPUTS[0], "what the actor outputs: action (a^S, the paper's); "
                               "authority (the robot's authority w, a^S = w a^R_pred + (1 - w) a^H); residual "
                               "(w within --residual-bound of the --pretrain-target's authority)",
                               arbitration.ACTOR_OUTPUTS)
    residual_bound: float = option(authority.Rule().bound, "actor output residual: how far (in authority) the "
                                   "actor may move from its pretraining target's")
    pretrain_target: str = option(authority.TARGETS[0], "what the actor's pretraining imitates: robot (full robot "
                                  "authority, the paper's); blend (Linear blending's authority); lead (the robot "
                                  "leads where the sub-policies agree within --lead-angle); steady (lead, and "
                                  "elsewhere full authority for a steady user, alpha^2 for an unsteady one; needs "
                                  "--unsteadiness-memory)", authority.TARGETS)
    lead_angle: float = option(30.0, "pretrain targets lead and steady: the angle (degrees) within which the "
                               "sub-policies agree")
    unsteadiness_memory: float = option(0.0, "s_t ends with the user's unsteadiness, a moving average of how far "
                                        "each fresh command moves from the last, with this memory in (0, 1); 0: "
                                        "the paper's s_t, without it")
    steady_scale: float = option(_PRETRAIN.steady_scale, "pretrain target steady: the unsteadiness (units of the "
                                 "top speed) from which the user is not trusted to be steady")

    def replace(self, **kw: Any) -> TrainConfig:
        return dataclasses.replace(self, **kw)

    def validate(self) -> TrainConfig:
        check = Fields(self, "--", error=UsageError, flags={"ddpg": "ddpg"})
        if not isinstance(self.ddpg, ddpg_lib.DDPGConfig):
            check.fail("ddpg", "must be a DDPGConfig")
        check.integer("seeds", "chunk", "pretrain_episodes", "pretrain_steps", "eval_episodes", low=1, high=MAX_COUNT)
        check.seed("seed")
        self.ddpg.validate(flags={f: DDPG_FLAGS.get(f, "ddpg." + f) for f in ddpg_lib.DDPGConfig.__dataclass_fields__},
                           error=UsageError)
        episode_length = env_lib.scene_config(self.scene).episode_length if self.scene in env_lib.SCENES else None
        if episode_length is not None and self.ddpg.episode_length != episode_length:
            raise UsageError(f"ddpg.episode_length={self.ddpg.episode_length!r}: must be the scene's, {episode_length}")
        if self.ddpg.num_episodes % self.chunk:
            check.fail("chunk", f"must divide --episodes={self.ddpg.num_episodes}")
        for f in dataclasses.fields(self):
            if f.metadata.get("choices") is not None:
                check.choice(f.name, f.metadata["choices"])
            if f.metadata.get("names") is not None:
                check.names(f.name, f.metadata["names"], "variant" if f.name == "variants" else "user")
        check.number("lead_angle", "steady_scale", low=0, open_low=True, scalar=True)
        check.number("unsteadiness_memory", low=0, high=1, open_high=True, scalar=True)
        check.number("residual_bound", low=0, high=1, scalar=True)
        if self.pretrain_target == "steady" and not self.unsteadiness_memory:
            check.fail("pretrain_target", "steady reads the user's unsteadiness: set --unsteadiness-memory too")
        check.number("intent_beta", low=0, scalar=True)
        check.number("wrong_object_reward", "collision_reward", scalar=True)
        check.number("speed_reward_weight", low=0, scalar=True)
        check.number("peak_threshold", low=0, high=1, scalar=True)
        check.choice("preset", PRESETS)
        if self.subpolicy is not None and not isinstance(self.subpolicy, (str, os.PathLike)):
            check.fail("subpolicy", "must be a folder's path (a str), or None for the packaged sub-policy")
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
            reward_wrong_goal=float(self.wrong_object_reward), reward_collision=float(self.collision_reward))

    def rule(self) -> authority.Rule | None:
        """The rule a residual actor refines: its pretraining target's authority (None unless
        --actor-output residual)."""
        if self.actor_output != "residual":
            return None
        return authority.Rule(self.pretrain_target, float(self.lead_angle), float(self.steady_scale),
                              float(self.residual_bound))

    def pretrain_config(self) -> learning.PretrainConfig:
        return learning.PretrainConfig(episodes=self.pretrain_episodes, head_steps=self.pretrain_steps,
                                          actor_steps=self.pretrain_steps, target=self.pretrain_target,
                                          lead_angle=float(self.lead_angle), steady_scale=float(self.steady_scale))


PRESETS = {
    "cpu": TrainConfig(),
    "paper": TrainConfig(preset="paper", seeds=12, chunk=20,
                         ddpg=TASK_DDPG.replace(num_episodes=200, batch_size=128, buffer_size=50_000),
                         pretrain_episodes=64, pretrain_steps=2000, eval_episodes=100),
}
# Beyond the paper (docs/results.md, "Beyond the paper: better than blending"): the paper preset
# with s_t ending with the user's unsteadiness (memory 0.95), and an actor that reads the goal
# scores and outputs the robot's authority within 0.1 of the "steady" rule's (the robot leads
# where the sub-policies agree within 15 degrees; elsewhere full authority for a steady user and
# alpha^2 for an unsteady one, from an unsteadiness of 0.25 on), pretrained toward that rule and
# refined by DDPG at a third of the paper's actor learning rate; chosen on validation episodes by
# docs/beyond_sweep.py.
PRESETS["beyond"] = PRESETS["paper"].replace(
    preset="beyond", actor_input="scores", actor_output="residual", residual_bound=0.1, unsteadiness_memory=0.95,
    pretrain_target="steady", steady_scale=0.25, lead_angle=15.0, ddpg=PRESETS["paper"].ddpg.replace(actor_lr=3e-4))


def make_task(config: TrainConfig, env: env_lib.BaxterReach, policy: subpolicy.SubPolicy,
              user_names: tuple[str, ...]) -> arbitration.ArbitrationEnv:
    """The task of a run of `config` (its scene's `env`, sub-policy, intent, decision test, user
    set, actor) with these users."""
    c = env.config
    return arbitration.ArbitrationEnv(
        env, policy, user_names=user_names, user_set=config.user_set, actor_input=config.actor_input,
        actor_output=config.actor_output, unsteadiness_memory=float(config.unsteadiness_memory),
        rule=config.rule(), speed_reward_weight=float(config.speed_reward_weight),
        vonmises_config=vonmises.VonMisesConfig(method=config.decision_test,
                                                peak_threshold=float(config.peak_threshold)),
        intent_config=intent_lib.IntentConfig(evidence=config.intent_evidence, cost=config.intent_cost,
                                              beta=float(config.intent_beta), max_speed=c.max_speed, dt=c.dt))


class Program:
    """The compiled training program for one run config (built once, called per chunk)."""

    def __init__(self, config: TrainConfig, devices: int | None = None):
        self.config = config
        self.env = env_lib.BaxterReach(config.env_config())
        self.policy = subpolicy.load(config.subpolicy, self.env.config)
        self._tasks: dict[tuple[str, ...], arbitration.ArbitrationEnv] = {}
        self.arb_env = self.arbitration_env(config.train_users)
        self.trainer = learning.make_trainer(self.arb_env, config.ddpg, config.pretrain_config())
        variants = np.asarray([arbitration.VARIANTS.index(v) for v in config.variants], np.int32)
        # Programs: variant-major, seeds inner; the same seed keys for both variants so the
        # variants differ only in their reward. Made in numpy and placed: no XLA program.
        self.variant_ids = jax.device_put(np.repeat(variants, config.seeds))
        self.seed_ids = jax.device_put(np.tile(np.arange(config.seeds, dtype=np.int32), len(config.variants)))
        # Programs are sharded over a one-axis device mesh (padded to a multiple of the device
        # count); on one device this is plain jit(vmap).
        self.mesh = sharding.make_mesh(devices)
        self.init = sharding.sharded_vmap(self.trainer.init, self.mesh)
        chunk = config.chunk
        # The chunk runs every draw of its episodes' steps: its PRNG in fused XLA ops, not one
        # kernel a draw (`compilation.prng_lowering`).
        self.run_chunk = sharding.sharded_vmap(lambda s, v: self.trainer.run_episodes(s, v, chunk), self.mesh,
                                               compiler_options=sharding.LOOP_COMPILER_OPTIONS, prng_kernel=False)
        self._state_shape = None

    def arbitration_env(self, user_names: tuple[str, ...]) -> arbitration.ArbitrationEnv:
        """The run's task (scene, sub-policy, intent, user set) with these users; one object per
        set of users (the evaluation's compiled programs are kept per task object)."""
        user_names = tuple(user_names)
        if user_names not in self._tasks:
            self._tasks[user_names] = make_task(self.config, self.env, self.policy, user_names)
        return self._tasks[user_names]

    def keys(self) -> jax.Array:
        """Each program's PRNG key: the run's seed folded with the program's seed index."""
        return _program_keys(self.config.seed, self.seed_ids)

    def initial_state(self):
        return self.init(self.keys(), self.variant_ids)

    def state_shape(self, known=None):
        """The training state's shapes and dtypes (kept): `known` where given (the kept set-up
        program's outputs, `arbjax.run.training`), else `jax.eval_shape` of the trainer's
        `init_shapes`, which builds the state without tracing the pretraining."""
        if self._state_shape is None and known is not None:
            self._state_shape = known
        if self._state_shape is None:
            keys = jax.eval_shape(lambda ids: _program_keys(self.config.seed, ids), self.seed_ids)
            self._state_shape = jax.eval_shape(jax.vmap(self.trainer.init_shapes), keys, self.variant_ids)
        return self._state_shape


@functools.partial(jax.jit, static_argnums=0)
def _program_keys(seed: int, seed_ids: jax.Array) -> jax.Array:
    """`fold_in(PRNGKey(seed), i)` for each seed index `i`, as one small program."""
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(seed_ids)
