"""The main job's training chunk against `train_throughput.py`'s and against variants of itself,
per episode, side by side in one process: which difference makes the main job's chunk slower per
episode than that benchmark's.

The programs (`--which`), each vmapped over `--programs` agents and compiled once, with each
replay buffer size of `--buffers`:
- `train_throughput`: `train_throughput.build` (its own task and networks);
- `main job`: `arbjax.run.program.Program` of the paper preset, as `python -m arbjax.train
  --preset paper` builds it (its users, intent, decision test and networks), with
  `--programs / 2` seeds x its two reward variants, compiled directly;
- `main job, exported`: the same program through the main job's own compile path, its kept
  `jax.export` artifact (`arbjax.run.training.compiled_program`);
- `main job, paper schedule`: the paper preset's warm-up and actor delay instead of the others'
  one warm-up episode and the actor learning from the first update, timed once past both;
- `paper preset`: the paper preset itself (its pretraining too) but for the agents, the chunk
  and the buffer, timed once past the warm-up and the actor's delay.
The others have a short pretraining (untimed); all run `--episodes` episodes a chunk. After a
first chunk, five chunks of each program are timed, each going on from the last (the median); the
programs alternate, `--rounds` times.

    python benchmarks/step_gap.py [--programs 24] [--episodes 10] [--rounds 2] [--which ...] [--buffers ...]
                                  [--no-append]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import jax
import numpy as np

try:
    from benchmarks import _common, train_throughput
except ImportError:  # run as a script from the benchmarks folder
    import _common
    import train_throughput

import arbjax
from arbjax import compilation, sharding
from arbjax.run import exported, training
from arbjax.run.program import Program

BUFFERS = (20_000, 50_000)
WHICH = ("train_throughput", "main job", "main job, exported", "main job, paper schedule", "paper preset")
"""The programs `--which` chooses from (the module docstring says what each is)."""


def build(which: str, programs: int, episodes: int, buffer_size: int):
    """(compiled chunk, its first state, variants) of one of the programs (`WHICH`)."""
    if which == "train_throughput":
        init, run, keys, variants, _ = train_throughput.build(programs, episodes, 1, buffer_size)
        state = init(keys, variants)
        return compilation.compile_lowered(train_throughput.lower_run(run, state, variants)), state, variants
    paper = arbjax.PRESETS["paper"]
    if which == "paper preset":  # the main job's own config but for the agents, chunk and buffer
        config = paper.replace(seeds=programs // 2, chunk=episodes, ddpg=paper.ddpg.replace(buffer_size=buffer_size))
    else:
        schedule = {} if which == "main job, paper schedule" else {"warmup_episodes": 1, "actor_delay_episodes": 0}
        config = paper.replace(seeds=programs // 2, chunk=episodes, pretrain_episodes=4, pretrain_steps=50,
                               ddpg=paper.ddpg.replace(buffer_size=buffer_size, **schedule))
    program = Program(config)
    state = program.initial_state()
    if which == "main job, exported":  # as `arbjax.run.training.train` compiles and calls it
        run = training.compiled_program(program, f"training program ({episodes} episodes a call)",
                                        program.run_chunk, (state, program.variant_ids),
                                        sharding.LOOP_COMPILER_OPTIONS)
    else:
        run = compilation.compile_lowered(program.run_chunk.lower(state, program.variant_ids))
    if which in ("main job, paper schedule", "paper preset"):  # past the warm-up and the actor's delay
        while int(np.max(np.asarray(state.episode))) < paper.ddpg.warmup_episodes + paper.ddpg.actor_delay_episodes:
            state, _ = run(state, program.variant_ids)
    return run, state, program.variant_ids


def ms_per_episode(compiled, state, variants, episodes: int) -> float:
    """The median of five chunks after a first one, per episode (`train_throughput.time_chunks`)."""
    times, _, _ = train_throughput.time_chunks(compiled, state, variants, 5)
    return statistics.median(times) / episodes * 1e3


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--programs", type=int, default=24, help="agents vmapped in each program (even)")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per timed chunk")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--which", nargs="+", default=list(WHICH[:2]), choices=WHICH,
                        help="the programs: train_throughput's, the main job's `Program` compiled directly, the same "
                             "through the main job's kept `jax.export` artifact (`training.compiled_program`), with "
                             "the paper preset's warm-up and actor delay (timed past them), and the paper preset "
                             "itself, its pretraining too")
    parser.add_argument("--buffers", nargs="+", type=int, default=list(BUFFERS), help="replay buffer sizes")
    parser.add_argument("--no-append", action="store_true", help="print only, record nothing")
    args = parser.parse_args(argv)
    if args.programs < 2 or args.programs % 2:
        parser.error(f"--programs {args.programs}: an even number of agents, 2 or more (seeds x two variants)")
    if args.episodes < 1 or args.rounds < 1:
        parser.error(f"--episodes {args.episodes} and --rounds {args.rounds}: 1 or more each")
    compilation.configure()  # the main job's compile settings (its chunk's draws as XLA ops all the same)
    if "main job, exported" in args.which:  # the kept artifacts live beside the persistent cache
        jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="arbjax-step-gap-"))
        if not exported.usable():
            parser.error("--which 'main job, exported': programs cannot be kept here (jax.export's serialiser, "
                         "flatbuffers, is not importable, or there is more than one device)")
    built, compile_s = {}, {}
    for which in args.which:
        for buffer_size in args.buffers:
            start = time.perf_counter()
            built[which, buffer_size] = build(which, args.programs, args.episodes, buffer_size)
            compile_s[which, buffer_size] = time.perf_counter() - start
            print(f"{which}, buffer {buffer_size:,}: built and compiled in {compile_s[which, buffer_size]:.1f} s",
                  flush=True)
    horizon = arbjax.PRESETS["paper"].ddpg.episode_length
    times = {k: [] for k in built}
    for r in range(args.rounds):
        for k, (compiled, state, variants) in built.items():
            times[k].append(ms_per_episode(compiled, state, variants, args.episodes))
            print(f"round {r + 1}: {k[0]}, buffer {k[1]:,}: {times[k][-1]:.2f} ms per episode", flush=True)
    rows = [[which, f"{buffer_size:,}", f"{compile_s[which, buffer_size]:.1f}",
             " / ".join(f"{t:.2f}" for t in times[which, buffer_size]),
             " / ".join(f"{t / horizon * 1e3:.1f}" for t in times[which, buffer_size])]
            for which, buffer_size in built]
    table = _common.markdown_table(
        ["chunk", "buffer (transitions)", "build and compile (s)", "ms per episode, each round",
         "us per scan step, each round"], rows)
    print(table)
    if not args.no_append:
        _common.append_results(
            "The main job's chunk against train_throughput's (benchmarks/step_gap.py)", _common.command_line(), table,
            notes=f"{args.programs} agents a program, {args.episodes} episodes of {horizon} steps a chunk, one DDPG "
                  "update (batch 128) per step; each figure the median of five chunks after a first one; the "
                  f"programs alternate, {args.rounds} rounds. `main job`: the paper preset's `Program` with those "
                  "settings, one warm-up episode and the actor learning from the first update, compiled directly; "
                  "`main job, exported`: the same through the main job's kept `jax.export` artifact "
                  "(`training.compiled_program`, as `python -m arbjax.train` calls it); `main job, paper schedule`: "
                  "the paper preset's warm-up and actor delay, timed past them; `paper preset`: that preset itself (its "
                  "pretraining too) but for the agents, chunk and buffer, timed past them; `train_throughput`: that "
                  "benchmark's `build`. Build and compile: the program's set-up (a short pretraining) and its "
                  "chunk's compile.")


if __name__ == "__main__":
    main()
