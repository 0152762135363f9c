"""Compile time of the main job's programs: HLO size, cold and warm compile seconds.

For each preset (`--presets`, default cpu and paper) and each of its programs (`train.lower_main_job`:
set-up, training chunk, evaluation) it reports

- the ops of the program lowered for the CPU and for CUDA (StableHLO, counted on this machine
  with no GPU: a deterministic proxy for compile time that `tests/test_compile_size.py` pins);
- on this machine's device, the cold compile (no persistent cache) and the warm one (the
  executable loaded from a fresh persistent cache that the cold compile filled).

    python benchmarks/compile_time.py                 # both presets
    python benchmarks/compile_time.py --presets cpu   # the main job's only

It prints the table and records it (`benchmarks/results/`, `benchmarks/README.md`).
"""

from __future__ import annotations

import argparse
import pathlib
import re
import shutil
import sys
import tempfile
import time

import jax

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _common  # noqa: E402

from arbjax import compilation, train  # noqa: E402

OP = re.compile(r"\b(?:stablehlo|chlo|sdy|func|mhlo)\.[a-z_]+")


def op_count(lowered) -> int:
    """The ops of a lowered program's StableHLO text."""
    return len(OP.findall(lowered.as_text()))


def sizes(config: train.TrainConfig) -> dict[str, dict[str, int]]:
    """{program: {"cpu": ops, "cuda": ops}} for a run config, lowered on shapes alone."""
    compilation.configure()
    program = train.Program(config)
    out: dict[str, dict[str, int]] = {}
    for platform in ("cpu", "cuda"):
        for name, lowered in train.lower_main_job(program, (platform,)).items():
            out.setdefault(name, {})[platform] = op_count(lowered)
    return out


def compile_seconds(config: train.TrainConfig) -> dict[str, dict[str, float]]:
    """{program: {"cold": s, "warm": s}} on this machine's device, in the persistent cache that
    `main` set up empty (JAX reads its folder once a process, so one folder serves every
    preset; their programs differ in shape and never share an entry)."""
    out: dict[str, dict[str, float]] = {}
    for state in ("cold", "warm"):
        jax.clear_caches()
        program = train.Program(config)  # new jitted functions: nothing in memory
        for name, lowered in train.lower_main_job(program).items():
            start = time.perf_counter()
            compilation.compile_lowered(lowered)
            out.setdefault(name, {})[state] = time.perf_counter() - start
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", nargs="+", default=["cpu", "paper"], choices=tuple(train.PRESETS))
    parser.add_argument("--sizes-only", action="store_true", help="HLO sizes only, no compile")
    parser.add_argument("--no-append", action="store_true", help="print only, record nothing (benchmarks/results, README.md)")
    args = parser.parse_args(argv)
    compilation.configure()
    cache = tempfile.mkdtemp(prefix="arbjax-compile-bench-")
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    rows, records = [], []
    for preset in args.presets:
        config = train.PRESETS[preset]
        size = sizes(config)
        secs = {} if args.sizes_only else compile_seconds(config)
        for name in size:
            record = {"preset": preset, "program": name, "ops_cpu": size[name]["cpu"], "ops_cuda": size[name]["cuda"],
                      **({f"{k}_s": round(v, 2) for k, v in secs[name].items()} if secs else {})}
            records.append(record)
            rows.append([preset, name, str(record["ops_cpu"]), str(record["ops_cuda"]),
                         f"{record['cold_s']:.1f}" if secs else "-", f"{record['warm_s']:.2f}" if secs else "-"])
    table = _common.markdown_table(
        ["preset", "program", "ops (CPU)", "ops (CUDA)", f"compile cold (s, {jax.devices()[0].platform})",
         "compile warm (s)"], rows)
    print(table)
    notes = ("Ops: StableHLO ops of each program lowered on shapes alone (`train.lower_main_job`); CUDA's with "
             "JAX's one-kernel threefry (`arbjax.compilation`), but for the training chunk's, whose draws are XLA ops "
             "(`compilation.prng_lowering`). Cold: compiled with an empty persistent cache; "
             "warm: loaded from the cache the cold compile filled.")
    if not args.no_append:
        out = _common.append_results("Compile time", _common.command_line(), table, notes)
        print(f"wrote {out}")
    shutil.rmtree(cache, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
