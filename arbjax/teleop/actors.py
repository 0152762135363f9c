"""A trained run as the teleoperation page uses it: its task and assisting actors (`load_run`,
read as `arbjax.evaluate` reads them), and the page's step compiled once (`CompiledStep`)."""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Any

import jax
import jax.numpy as jnp

from arbjax import compilation
from arbjax.run import loading
from arbjax.teleop import core


@dataclasses.dataclass(frozen=True)
class LoadedRun:
    """A run's task (every user of Table 1) and assisting actors (Combined, Environment reward)."""

    run_dir: pathlib.Path
    checkpoint: pathlib.Path
    task: Any  # the run's arbitration.ArbitrationEnv (`arbjax.load_run(...).task()`)
    actor_params: Any  # leaves (2, ...): [combined, env]
    methods: tuple[str, ...]  # the methods this run can assist with
    actor_seeds: dict[str, int]

    @property
    def env(self) -> Any:
        """The run's BaxterReach."""
        return self.task.env

    @property
    def policy(self) -> Any:
        """The run's sub-policy."""
        return self.task.subpolicy


def load_run(run_dir: str | pathlib.Path, actor_seed: str = "best") -> LoadedRun:
    """A training run's assisting actors, from `arbjax.load_run` (config.json, the newest
    finished checkpoint's actors): the best seed of each variant, or seed `actor_seed`.

    Raises:
      ValueError: the folder is not a run, has no finished checkpoint, or the seed is out of range.
    """
    run_dir = pathlib.Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"--run={run_dir}: no such folder")
    try:
        run = loading.load_run(run_dir)
    except ValueError as err:
        raise ValueError(f"--run={run_dir}: {err}") from None
    config = run.config
    if actor_seed == "best":
        seeds = run.best_seeds()
    else:
        try:
            seeds = {v: int(actor_seed) for v in config.variants}
        except ValueError:
            raise ValueError(f"--actor-seed={actor_seed!r}: a seed number, or best") from None
        if not 0 <= seeds[config.variants[0]] < config.seeds:
            raise ValueError(f"--actor-seed={actor_seed}: the run has {config.seeds} seeds")
    # The page's step takes [combined, env]; a run of one variant assists with it in both slots.
    pair = [run.actor(v if v in config.variants else config.variants[0], seeds.get(v, seeds[config.variants[0]]))
            for v in ("combined", "env")]
    params = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *pair)
    return LoadedRun(run_dir=run_dir, checkpoint=run.checkpoint, task=run.task(), actor_params=params,
                     methods=run.methods, actor_seeds=seeds)


class CompiledStep:
    """A run's reset and tick, jitted once and warmed up (sessions of the run can share it).

    `reset(key, goal) -> (state, view)`; `step(actor_params, state, action, method) -> (state,
    record, view)`: the whole tick, one compiled call.
    """

    def __init__(self, run: LoadedRun):
        task = core.make(run.task)

        def reset_fn(key, goal):
            state = task.reset(key, goal)
            return state, task.view(state)

        def tick_fn(params, state, action, method):
            nxt, rec = task.step(params, state, action, method)
            return nxt, rec, task.view(nxt)

        self.reset = compilation.jit(reset_fn)
        self.step = compilation.jit(tick_fn)
        t0 = time.perf_counter()
        state, _ = self.reset(jax.random.PRNGKey(0), jnp.int32(0))
        jax.block_until_ready(self.step(run.actor_params, state, jnp.zeros(2, jnp.float32), jnp.int32(0)))
        self.compile_s = time.perf_counter() - t0
