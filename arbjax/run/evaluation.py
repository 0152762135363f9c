"""`evaluate(run, episodes=..., seed=...) -> Tables`: Table 1 and Fig. 3 of a trained run, as data.

Two protocols:
- `sound`: every seed, `episodes` episodes each per user; means with 95% confidence intervals
  from Student's t over the per-seed means (seeds are the independent units);
- `paper`: the best model per method (highest mean return over its last 10 training episodes)
  and `paper_episodes` randomised episodes per user, as Table 1 reports them (counts, mean +- std).

`Tables.write(out)` writes both as Markdown and CSV, the sound protocol's episode statistics,
and the figures (`authority.png`, Fig. 3's last panels; `trajectories.png`, a Fig. 2-style
episode drawn from the evaluation's own rollouts). The seed 1234 gives the held-out episodes
docs/results.md reports; any other seed (777 by convention) gives validation episodes to
choose options on.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
import types
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from arbjax._validate import Fields
from arbjax.errors import UsageError, claim_output_folder, only_files, write_atomic
from arbjax.report.figures import plot_authority, plot_trajectories
from arbjax.report.tables import Evaluation, paper_markdown, paper_rows, sound_markdown, sound_rows, write_csv
from arbjax.run import folder as runs
from arbjax.run import memory
from arbjax.run.loading import Run, run_methods
from arbjax.run.program import MAX_COUNT
from arbjax.run.rollouts import compile_protocols, figure_of, protocol_keys, start_protocols
from arbjax.task import arbitration

# An output folder of an arbjax older than the output markers holds only these (`arbjax.errors`).
OUTPUT_FILES = only_files(runs.EVAL_FILES)
HELD_OUT_SEED = 1234  # the evaluation episodes docs/results.md reports
PAPER_EPISODES = 15  # Table 1's episodes per user


@dataclasses.dataclass(frozen=True)
class Tables:
    """An evaluation of a run: Table 1's rows under both protocols, and the sound protocol's
    episodes (`evaluation`: per-episode statistics, per-step traces, the figure's episode)."""

    source: str  # which agents: the checkpoint, and how much of its run it saw
    sound: list[dict[str, Any]]
    paper: list[dict[str, Any]]
    evaluation: Evaluation
    env_config: Any
    summary: dict[str, Any]

    def sound_markdown(self) -> str:
        return sound_markdown(self.sound)

    def paper_markdown(self) -> str:
        return paper_markdown(self.paper)

    def write(self, out: str | pathlib.Path, flag: str = "out") -> pathlib.Path:
        """Writes the tables, the episodes' statistics and the figures into the folder `out`:
        new, empty, or one arbjax wrote (it is marked as the evaluation's); `flag` names it in
        the error otherwise."""
        out = claim_output_folder(pathlib.Path(out), "arbjax.evaluate", flag, OUTPUT_FILES)
        write_csv(self.sound, out / "table1_sound.csv")
        write_atomic(out / "table1_sound.md", f"{self.source}\n\n{self.sound_markdown()}")
        np.savez_compressed(out / "episodes_sound.npz", **{f"stats_{k}": v for k, v in self.evaluation.stats.items()})
        plot_authority(self.evaluation, out / "authority.png")
        plot_trajectories(self.env_config, self.evaluation, out / "trajectories.png")
        write_csv(self.paper, out / "table1_paper.csv")
        write_atomic(out / "table1_paper.md", f"{self.source}\n\n{self.paper_markdown()}")
        write_atomic(out / "summary.json", json.dumps(self.summary, indent=2))
        return out


def source_line(checkpoint: pathlib.Path, episodes_done: int, episodes_planned: int) -> str:
    """Which agents an evaluation's tables are of: the checkpoint, and how much of its run it saw."""
    line = f"Agents: checkpoint {checkpoint}, after {episodes_done} of the run's {episodes_planned} training episodes"
    if episodes_done < episodes_planned:
        line += " (warning: the run stopped early; --resume with python -m arbjax.train finishes it)"
    return line + "."


def check_episodes(episodes: int, paper_episodes: int) -> None:
    """UsageError naming the flag unless each count is an integer in [2, MAX_COUNT] (the
    evaluation program's int32 indices)."""
    for flag, value in (("--episodes", episodes), ("--paper-episodes", paper_episodes)):
        if not isinstance(value, int) or isinstance(value, bool) or not 2 <= value <= MAX_COUNT:
            raise UsageError(f"{flag}={value!r}: must be an integer in [2, {MAX_COUNT}]")


def check_seed(seed: int, flag: str = "--seed") -> None:
    """UsageError naming the flag unless `seed` is an integer a PRNG key takes (an int64)."""
    Fields(types.SimpleNamespace(seed=seed), "", error=UsageError, flags={"seed": flag}).seed("seed")


def task_of(run: Run) -> arbitration.ArbitrationEnv:
    """The run's task with every simulated user; the training program's, where `run` has it."""
    if run.program is not None and run.program.config == run.config:
        return run.program.arbitration_env(arbitration.EVAL_USERS)
    return run.task(arbitration.EVAL_USERS)


def compile_ahead(program: Any, episodes: int | None = None, paper_episodes: int = PAPER_EPISODES) -> list:
    """Begins compiling, in a worker thread, the program `evaluate` will call for a run of the
    training `program` (`arbjax.run.program.Program`): both protocols' rollouts, on the actors'
    shapes; `evaluate` then waits for it instead of compiling. Returns its Future, in a list."""
    config = program.config
    episodes = config.eval_episodes if episodes is None else episodes
    task = program.arbitration_env(arbitration.EVAL_USERS)
    actors = program.state_shape().actor_params
    methods = run_methods(config)
    return [compile_protocols(task, actors, config.variants, arbitration.EVAL_USERS, methods, config.seeds, episodes,
                              paper_episodes, figure=figure_of(methods))]


def evaluate(run: Run, episodes: int | None = None, seed: int = HELD_OUT_SEED,
             paper_episodes: int = PAPER_EPISODES, meanwhile: Callable[[], Any] | None = None) -> Tables:
    """Table 1 of `run` (a `Run`, from `arbjax.train` or `arbjax.load_run`) under both protocols.

    Both protocols' rollouts are one program (`rollouts.start_protocols`), dispatched first and
    waited for after, so that the host does `meanwhile`'s work while the device rolls out.

    Args:
      episodes: the sound protocol's episodes per seed and user (default: the run's
        `eval_episodes`).
      seed: PRNG seed of the evaluation episodes (`HELD_OUT_SEED` gives the held-out ones).
      paper_episodes: the paper protocol's episodes per user.
      meanwhile: host work to do while the device rolls out (the main job draws the training
        curves), called once the program is dispatched.

    Raises:
      UsageError: naming a bad count.
    """
    if not isinstance(run, Run):
        raise UsageError(f"run={run!r}: must be a Run (from arbjax.train or arbjax.load_run(folder))")
    if meanwhile is not None and not callable(meanwhile):
        raise UsageError(f"meanwhile={meanwhile!r}: must be a callable or None")
    config = run.config
    episodes = config.eval_episodes if episodes is None else episodes
    check_episodes(episodes, paper_episodes)
    check_seed(seed, "seed")
    memory.check_evaluation(config, episodes, paper_episodes)
    t0 = time.time()
    task = task_of(run)
    methods = run.methods
    key, paper_key = protocol_keys(seed)
    # Paper protocol: best model per learned method; the baselines use seed 0's scenes. Both
    # protocols' rollouts are one program's call.
    best = run.best_seeds()
    sound, pending = start_protocols(task, run.actor_params, config.variants, arbitration.EVAL_USERS, methods,
                                     config.seeds, episodes, key, paper_episodes, paper_key,
                                     [best.get(m, 0) for m in methods], figure=figure_of(methods))
    if meanwhile is not None:
        meanwhile()
    ev = sound.result()
    paper_tables = [paper_rows(p.result()) for p in pending]
    paper = [r for ui in range(len(arbitration.EVAL_USERS)) for t in paper_tables for r in t[ui:ui + 1]]
    summary = {
        "checkpoint": str(run.checkpoint), "episodes_trained": run.episodes,
        "episodes_planned": config.ddpg.num_episodes, "episodes_per_seed": episodes,
        "paper_episodes": paper_episodes, "seed": seed, "best_seeds": best, "seconds": time.time() - t0,
        "device": str(jax.devices()[0].device_kind)}
    return Tables(source_line(run.checkpoint, run.episodes, config.ddpg.num_episodes), sound_rows(ev), paper, ev,
                  task.env.config, summary)
