"""A trained run as data: `Run` and `load_run(path)`, the one loader of a run folder.

`load_run` reads config.json, the metrics and the newest finished checkpoint's actors alone
(an orbax partial restore, shaped by `jax.eval_shape` of the actor's init): it neither builds
nor traces the training program, and never reads the replay buffers. The evaluation, the
diagnostics and the teleoperation page all load a run through it.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from arbjax import env as env_lib
from arbjax import subpolicy as subpolicy_lib
from arbjax._validate import is_int
from arbjax.errors import UsageError, quiet_failed_restore
from arbjax.run import folder as runs
from arbjax.run.program import TrainConfig, make_task
from arbjax.task import arbitration, methods


@dataclasses.dataclass(frozen=True)
class Run:
    """A training run: its folder, options, and the actors of its newest finished checkpoint.

    `actor_params` stacks the `config.seeds x len(config.variants)` agents variant-major, seeds
    inner, as the training program holds them (`Run.actor` picks one).
    """

    path: pathlib.Path
    config: TrainConfig
    actor_params: Any
    episodes: int  # episodes trained (the checkpoint's)
    checkpoint: pathlib.Path | None
    # The training `Program` where this process built it (`train`), for the evaluation to reuse.
    program: Any = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def methods(self) -> tuple[str, ...]:
        """The Table 1 methods this run can assist with: its learned variants and the baselines."""
        return run_methods(self.config)

    def metrics(self) -> list[dict[str, Any]]:
        """The training metrics, one row per episode, seed and variant (`metrics.jsonl`)."""
        return runs.read_metrics(self.path, self.config.seeds)

    def best_seeds(self) -> dict[str, int]:
        """{variant: the seed with the best training return over its last 10 episodes}."""
        return runs.best_seeds(self.path, self.config.variants, self.config.seeds, upto=self.episodes)

    def actor(self, variant: str, seed: int) -> Any:
        """The actor parameters of one agent."""
        if not isinstance(variant, str) or variant not in self.config.variants:
            raise UsageError(f"variant={variant!r}: the run trained {self.config.variants}")
        if not is_int(seed) or not 0 <= seed < self.config.seeds:
            raise UsageError(f"seed={seed!r}: must be an integer in [0, {self.config.seeds}) (the run's seeds)")
        i = self.config.variants.index(variant) * self.config.seeds + seed
        return jax.tree_util.tree_map(lambda x: x[i], self.actor_params)

    def environment(self) -> env_lib.BaxterReach:
        return env_lib.BaxterReach(self.config.env_config())

    def task(self, user_names: tuple[str, ...] = arbitration.EVAL_USERS) -> arbitration.ArbitrationEnv:
        """The run's task with these simulated users (default: every user of Table 1)."""
        env = self.environment()
        return make_task(self.config, env, subpolicy_lib.load(self.config.subpolicy, env.config), user_names)


def run_methods(config: TrainConfig) -> tuple[str, ...]:
    """The methods a run of `config` evaluates: its learned variants, then the baselines."""
    return tuple(m for m in methods.METHODS if m in config.variants or m not in methods.LEARNED)


def actor_shapes(config: TrainConfig, task: arbitration.ArbitrationEnv) -> Any:
    """The stacked actor parameters' shapes and dtypes of a run of `config`, from the actor's
    init alone."""
    actor = task.actor()
    one = jax.eval_shape(lambda: actor.init(jax.random.PRNGKey(0), jnp.zeros(task.observation_size)))
    agents = config.seeds * len(config.variants)
    return jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct((agents,) + s.shape, s.dtype), one)


class NotTheConfigs(UsageError):
    """A checkpoint that reads, of another number of agents than the run's config.json names."""


def check_agents(path: pathlib.Path, shapes: Any) -> None:
    """UsageError unless the checkpoint at `path` holds as many agents' actors as `shapes`
    (the config's seeds x variants), read off its metadata before any array is made."""
    import orbax.checkpoint as ocp

    quiet_failed_restore(path)  # before the read: its warning, its threads' reports into a closed loop
    try:
        meta = ocp.PyTreeCheckpointer().metadata(pathlib.Path(path).resolve())
        if meta.item_metadata is None:
            raise ValueError("its metadata does not read")
        stored = meta.item_metadata["actor_params"]
        held = {int(leaf.shape[0]) for leaf in jax.tree_util.tree_leaves(stored) if len(leaf.shape)}
    except Exception as err:  # orbax raises many types for damaged or foreign files
        quiet_failed_restore(path)
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise UsageError(f"{path}: damaged, or not a checkpoint of this run's program ({first[:200]})") from err
    want = {int(s.shape[0]) for s in jax.tree_util.tree_leaves(shapes)}
    if len(held) == 1 and held != want:
        raise NotTheConfigs(f"{path}: holds {held.pop()} agents' actors, and config.json's seeds x variants is "
                            f"{want.pop()}")


def load_actors(path: pathlib.Path, shapes: Any) -> Any:
    """The `actor_params` of the checkpoint at `path`, checked against `shapes`."""
    import orbax.checkpoint as ocp

    check_agents(path, shapes)
    target = {"actor_params": jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), shapes)}
    try:
        restored = ocp.PyTreeCheckpointer().restore(
            pathlib.Path(path).resolve(), args=ocp.args.PyTreeRestore(item=target, partial_restore=True))
    except Exception as err:  # orbax raises many types for damaged or foreign files
        quiet_failed_restore(path)
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise UsageError(f"{path}: damaged, or not a checkpoint of this run's program ({first[:200]})") from err
    got = restored["actor_params"]
    want = target["actor_params"]
    if jax.tree_util.tree_structure(got) != jax.tree_util.tree_structure(want):
        raise UsageError(f"{path}: its actor is not the one this run's config builds")
    bad = [jax.tree_util.keystr(p) for (p, a), b in zip(jax.tree_util.tree_leaves_with_path(got),
                                                         jax.tree_util.tree_leaves(want))
           if np.shape(a) != np.shape(b)]
    if bad:
        raise UsageError(f"{path}: shapes differ from this run's actor at {bad[:3]}")
    return jax.device_put(got)  # placed as they are: no XLA program per leaf


def load_run(path: str | os.PathLike, warn=None) -> Run:
    """The run in folder `path`: its config, metrics and newest finished checkpoint's actors.

    A damaged newer checkpoint is skipped with a warning (through `warn`, default stderr).

    Raises:
      UsageError: naming the folder or file: not a run, no finished checkpoint, a damaged
        config, metrics or checkpoint, or a sub-policy that does not load.
    """
    if not isinstance(path, (str, os.PathLike)) or isinstance(path, bytes):
        raise UsageError(f"path={path!r}: must be a run folder's path (a str or os.PathLike)")
    run_dir = pathlib.Path(path)
    if not run_dir.is_dir():
        raise UsageError(f"{run_dir}: no such run folder")
    config = runs.read_config(run_dir)
    found = runs.checkpoints(run_dir)
    if not found:
        raise UsageError(f"{run_dir}: no finished checkpoint in {run_dir / 'checkpoints'}")
    runs.read_metrics(run_dir, config.seeds)  # a damaged metrics file is named now, not after the work
    env = env_lib.BaxterReach(config.env_config())
    try:
        policy = subpolicy_lib.load(config.subpolicy, env.config)
    except ValueError as err:
        raise UsageError(f"{run_dir}: its sub-policy: {err}") from None
    shapes = actor_shapes(config, make_task(config, env, policy, arbitration.EVAL_USERS))
    damaged = []
    for checkpoint, episodes in reversed(found):
        try:
            params = load_actors(checkpoint, shapes)
        except NotTheConfigs as err:  # the config.json is what is wrong: no older checkpoint is tried
            raise UsageError(f"{run_dir}: {err}") from None
        except UsageError as err:
            damaged.append(err)
            continue
        if not all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(params)):
            raise UsageError(f"{checkpoint}: the actors' parameters are not finite (the training diverged before "
                             "this checkpoint): train the run again, with smaller learning rates")
        for err in damaged:
            (warn or _stderr)(f"warning: {err}; using {checkpoint} (episode {episodes}) instead")
        return Run(run_dir, config, params, episodes, checkpoint)
    raise UsageError(f"{run_dir}: every checkpoint is damaged (the newest: {damaged[0]})")


def run_from_state(path: pathlib.Path, config: TrainConfig, actor_params: Any, episodes: int,
                   checkpoint: pathlib.Path | None, program: Any = None) -> Run:
    """The `Run` of a training that has just finished (its actors still on the devices)."""
    return Run(pathlib.Path(path), config, actor_params, episodes, checkpoint, program)


def _stderr(message: str) -> None:
    import sys

    print(message, file=sys.stderr)
