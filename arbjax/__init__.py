"""arbjax: learning to arbitrate human and robot control, end to end in JAX/MJX.

Implements Oh, Toussaint and Mainprice, *Learning to Arbitrate Human and Robot Control using
Disagreement between Sub-Policies*: a Baxter planar-reach environment, goal-conditioned robot
sub-policies, Dragan-Srinivasa intent scores, a von Mises mixture decision-point test, and a
DDPG arbitration agent rewarded in hindsight.
"""

from arbjax.env import BaxterReach, EnvConfig, Observation, Scene, State
from arbjax.env import default_config as default_env_config
from arbjax.kinematics import ArmParams, forward_kinematics

__version__ = "0.1.0"

__all__ = [
    "ArmParams",
    "BaxterReach",
    "EnvConfig",
    "Observation",
    "Scene",
    "State",
    "default_env_config",
    "forward_kinematics",
]
