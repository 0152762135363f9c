"""Robot sub-policies (Sec. IV-B): one goal-conditioned network pi(s~, g) -> a^R_g by imitation.

The sub-policy state s~ of Sec. IV-B is the gripper position, `[cos phi, sin phi]` and the
obstacle position (with its radius); the network is conditioned on the goal's position.
Evaluating it for every goal of the scene with `vmap` gives the paper's "sub-policies".

`SubPolicyConfig.inputs` picks the state: `"position"` (the default, Sec. IV-B's list) or
`"position_velocity"`, which adds the gripper's velocity over the last step (the paper's
"In the training phase, we only consider the end-effector state (i.e., position and
velocity)" read literally). With the velocity the network learns mostly to continue the
motion it is given (its output follows the velocity input about one for one), so the three
goals' sub-policies barely differ and a noisy user's noise is integrated; it is kept for the
ablation in docs/results.md.

Inputs are expressed in the workspace frame (centred on the table, scaled by half its side) and
the goal and obstacle also relative to the gripper, which are functions of s~ and g; the output
is the planar gripper velocity divided by the top speed (a normalised action, |a| <= 1).

`python -m arbjax.subpolicy --dataset FILE --out DIR` trains it with optax (Adam, MSE on the
normalised actions), reports held-out imitation error with a progress bar, evaluates
robot-only control in the environment, and writes an orbax checkpoint with its config.
"""

from arbjax.subpolicy.checkpoint import (  # noqa: F401 - the package's API
    CHECKPOINT_VERSION,
    PACKAGED_CHECKPOINT,
    PACKAGED_CHECKPOINTS,
    WRITER,
    load,
    packaged_checkpoint,
    remove_unfinished,
    save,
)
from arbjax.subpolicy.network import (  # noqa: F401
    MLP,
    NUM_FEATURES,
    SubPolicy,
    SubPolicyConfig,
    apply_mlp,
    default_config,
    features,
    init_params,
)
from arbjax.subpolicy.training import robot_only_rollouts, summarise_rollouts, train  # noqa: F401
