"""The set-up program's memory against its sizes: what `arbjax.run.memory`'s bytes per item rest on.

The set-up program (pretraining and the replay buffers) of a preset is compiled at its own
`--pretrain-episodes` and `--buffer-size`, at more pretraining episodes, and at a larger buffer;
XLA's memory analysis of each compiled program (its working memory and its outputs) gives the
bytes each pretraining state and each buffered transition add, per agent, beside the figures
`memory.check_training` uses.

    python benchmarks/setup_memory.py                  # the cpu preset
    python benchmarks/setup_memory.py --preset paper

It prints the table and records it (`benchmarks/results/`, `benchmarks/README.md`).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _common  # noqa: E402

import arbjax  # noqa: E402
from arbjax import compilation  # noqa: E402
from arbjax.run import memory  # noqa: E402
from arbjax.run.program import Program  # noqa: E402


def analysed(config) -> tuple[int, int, float]:
    """(working bytes, output bytes, compile seconds) of `config`'s compiled set-up program."""
    program = Program(config)
    start = time.perf_counter()
    compiled = program.init.lower(program.keys(), program.variant_ids).compile()
    seconds = time.perf_counter() - start
    stats = compiled.memory_analysis()
    return stats.temp_size_in_bytes, stats.output_size_in_bytes, seconds


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu", choices=tuple(arbjax.PRESETS))
    parser.add_argument("--more-episodes", type=int, default=256, help="pretraining episodes added")
    parser.add_argument("--more-transitions", type=int, default=100_000, help="buffer transitions added")
    parser.add_argument("--no-append", action="store_true", help="print the table without recording it")
    args = parser.parse_args(argv)
    compilation.configure()  # the main job's compile settings; no persistent cache: each program compiled here
    base = arbjax.PRESETS[args.preset]
    agents = base.seeds * len(base.variants)
    configs = {
        "the preset's": base,
        f"+{args.more_episodes} pretraining episodes": base.replace(
            pretrain_episodes=base.pretrain_episodes + args.more_episodes),
        f"+{args.more_transitions:,} buffer transitions": base.replace(
            ddpg=base.ddpg.replace(buffer_size=base.ddpg.buffer_size + args.more_transitions)),
    }
    sizes = {}
    for name, config in configs.items():
        sizes[name] = analysed(config)
        print(f"{name}: working {sizes[name][0]:,} B, outputs {sizes[name][1]:,} B, compiled in "
              f"{sizes[name][2]:.1f} s", flush=True)
    total = {name: temp + out for name, (temp, out, _) in sizes.items()}
    names = list(configs)
    per_state = (total[names[1]] - total[names[0]]) / (args.more_episodes * base.ddpg.episode_length * agents)
    per_transition = (total[names[2]] - total[names[0]]) / (args.more_transitions * agents)
    rows = [[name, f"{c.pretrain_episodes}", f"{c.ddpg.buffer_size:,}", f"{sizes[name][0] / 2**20:.2f}",
             f"{sizes[name][1] / 2**20:.2f}", f"{sizes[name][2]:.1f}"] for name, c in configs.items()]
    table = _common.markdown_table(
        ["set-up program", "pretraining episodes", "buffer (transitions)", "working memory (MiB)", "outputs (MiB)",
         "compile (s)"], rows)
    table += "\n\n" + _common.markdown_table(
        ["per agent", "measured (B)", "`arbjax.run.memory` (B)"],
        [["a pretraining state", f"{per_state:.0f}", memory.PRETRAIN_BYTES_PER_STATE],
         ["a buffered transition", f"{per_transition:.0f}", memory.REPLAY_BYTES_PER_TRANSITION]])
    print(table)
    if not args.no_append:
        _common.append_results(
            f"The set-up program's memory, {args.preset} preset (benchmarks/setup_memory.py)", _common.command_line(),
            table, notes=f"{agents} agents ({base.seeds} seeds x {len(base.variants)} variants), episodes of "
                         f"{base.ddpg.episode_length} steps. Working memory and outputs: XLA's memory analysis of the "
                         "compiled program (`Compiled.memory_analysis()`: temporaries, outputs). Measured per agent: the "
                         "growth of the two together over the added states or transitions; `arbjax.run.memory`: the "
                         "bytes its check (`check_training`, before anything compiles) counts for each. The "
                         "transitions' figure is this preset's; the check's covers the presets' largest buffers "
                         "(tests/test_memory.py).")


if __name__ == "__main__":
    main()
