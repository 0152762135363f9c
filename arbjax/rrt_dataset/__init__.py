"""Imitation dataset of the robot sub-policies (Sec. IV-B): batched RRT + Gauss-Newton in JAX.

Modules: `config` (`DatasetConfig`), `rrt` (task-plane RRT checked with the whole arm),
`optimise` (Levenberg-Marquardt on joint waypoints), `dataset` (the batched pipeline with the
env replay, `generate`), `files` (`Dataset` and its file format: `save`, `load`). The CLI is
`python -m arbjax.rrt_dataset --num-trajectories 24000 --out DIR`.

    env = arbjax.env.BaxterReach()
    data = generate(env, jax.random.PRNGKey(0), 24000, DatasetConfig(batch_size=8192))
    save(data, "runs/rrt/rrt_dataset.npz")
    samples = load("runs/rrt/rrt_dataset.npz", expected_env_config=env.config).samples()
"""

from arbjax.rrt_dataset.config import DatasetConfig, default_config
from arbjax.rrt_dataset.dataset import Batch, Replay, generate, make_generate_batch, replay, solve_problem
from arbjax.rrt_dataset.files import (
    DISCARD_REASONS,
    FORMAT_VERSION,
    Dataset,
    DatasetMeta,
    checksum,
    load,
    read_header,
    save,
    seal_file,
)
from arbjax.rrt_dataset.optimise import Problem, Result, gauss_newton, initial_trajectory
from arbjax.rrt_dataset.rrt import Plan, Tree, check_edge, plan

__all__ = [
    "DISCARD_REASONS",
    "FORMAT_VERSION",
    "Batch",
    "Dataset",
    "DatasetConfig",
    "DatasetMeta",
    "Plan",
    "Problem",
    "Replay",
    "Result",
    "Tree",
    "check_edge",
    "checksum",
    "default_config",
    "gauss_newton",
    "generate",
    "initial_trajectory",
    "load",
    "make_generate_batch",
    "plan",
    "read_header",
    "replay",
    "save",
    "seal_file",
    "solve_problem",
]
