"""arbjax: learning to arbitrate human and robot control, end to end in JAX/MJX.

Implements Oh, Toussaint and Mainprice, *Learning to Arbitrate Human and Robot Control using
Disagreement between Sub-Policies*: a Baxter planar-reach environment, goal-conditioned robot
sub-policies, Dragan-Srinivasa intent scores, a von Mises mixture decision-point test, and a
DDPG arbitration agent rewarded in hindsight.
"""

import contextlib as _contextlib
import sys as _sys

from arbjax.errors import WithoutLines as _WithoutLines

# mujoco-mjx prints "Failed to import warp..." on import when its optional Warp backend is not
# installed; arbjax uses MJX's JAX backend, so those two lines are left out (every other passes).
with _contextlib.closing(_WithoutLines(_sys.stdout, ("Failed to import warp", "Failed to import mujoco_warp"))) as _out:
    with _contextlib.redirect_stdout(_out):
        from mujoco import mjx as _mjx  # noqa: F401

from arbjax import ddpg, sharding, subpolicy, vonmises
from arbjax.ddpg import DDPGConfig, make_train, make_train_fns
from arbjax.env import BaxterReach, EnvConfig, Observation, Scene, State
from arbjax.env import default_config as default_env_config
from arbjax.robot.kinematics import ArmParams, forward_kinematics

# The library's entry points for the paper's task: train a run (`train`, below), load one, evaluate one.
from arbjax.run.loading import Run, load_run
from arbjax.run.program import PRESETS, TrainConfig
from arbjax.subpolicy import SubPolicy
from arbjax.task import arbitration, intent, learning, users
from arbjax.task.arbitration import ArbitrationEnv, agreement_reward, make_relabel
from arbjax.task.learning import make_trainer, pretrain
from arbjax.task.users import UserConfig, make_user
from arbjax.vonmises import (
    VonMisesConfig,
    from_subpolicies,
    is_decision_point,
    is_multimodal,
    log_prob,
    mixture_log_prob,
)

__version__ = "0.1.0"

# The commands `python -m arbjax.train` and `python -m arbjax.evaluate` are also the library's
# functions `arbjax.train(config, ...)` and `arbjax.evaluate(run, ...)` (callable modules). They
# are imported on first use, so that `-m` runs each module once.
_COMMANDS = ("train", "evaluate")


def __getattr__(name):
    if name in _COMMANDS:
        import importlib

        return importlib.import_module(f"arbjax.{name}")
    raise AttributeError(f"module 'arbjax' has no attribute {name!r}")

__all__ = [
    "PRESETS",
    "Run",
    "TrainConfig",
    "load_run",
    "train",
    "ArbitrationEnv",
    "ArmParams",
    "BaxterReach",
    "DDPGConfig",
    "EnvConfig",
    "Observation",
    "Scene",
    "State",
    "SubPolicy",
    "UserConfig",
    "VonMisesConfig",
    "agreement_reward",
    "arbitration",
    "learning",
    "ddpg",
    "default_env_config",
    "forward_kinematics",
    "from_subpolicies",
    "intent",
    "is_decision_point",
    "is_multimodal",
    "log_prob",
    "make_relabel",
    "make_train",
    "make_train_fns",
    "make_trainer",
    "make_user",
    "mixture_log_prob",
    "pretrain",
    "sharding",
    "subpolicy",
    "users",
    "vonmises",
]
