"""The main job's two programs compiled for an H100 on a machine without a GPU: compile seconds.

`python -m arbjax.train` compiles two programs: `init` (pretraining, then the DDPG state) and the
chunk (`--chunk` episodes of training). This compiles both for an H100 (deviceless, as
`benchmarks/aot_kernels.py` does) with XLA's ops and with the fused kernels
(`--fused-update on --fused-step on`), and prints how long XLA took for each, with the number of
Pallas (Triton) kernels in the program. It says whether the kernels make XLA's compile slower;
it cannot say how long the GPU's own compile takes (that one also autotunes on the device, and
runs on another CPU).

    python benchmarks/aot_compile.py [--preset paper] [--programs init chunk] [--flags off on]

Needs JAX's CUDA plugin and `ptxas`, as `aot_kernels.py` does.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_SKIP_CUDA_CONSTRAINTS_CHECK", "1")

import jax  # noqa: E402

try:  # noqa: E402
    from benchmarks import _common, aot_kernels
except ImportError:  # run as a script from the benchmarks folder
    import _common
    import aot_kernels

from arbjax import sharding, train  # noqa: E402

PROGRAMS = ("init", "chunk")
FLAGS = {"off": {}, "on": {"fused_update": "on", "fused_step": "on"}}
TRITON = 'custom_call_target="__gpu$xla.gpu.triton"'


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="paper", choices=sorted(train.PRESETS))
    parser.add_argument("--programs", nargs="+", default=list(PROGRAMS), choices=PROGRAMS)
    parser.add_argument("--flags", nargs="+", default=list(FLAGS), choices=list(FLAGS),
                        help="off: XLA's ops; on: --fused-update on --fused-step on")
    parser.add_argument("--no-append", action="store_true")
    return parser.parse_args(argv)


def compile_program(program: train.Program, name: str, target) -> tuple[float, float, int]:
    """(lowering seconds, compile seconds, Pallas kernels) of one of ``program``'s programs for
    ``target``, vmapped over its agents as the main job runs them on one device."""
    keys, variants = (aot_kernels.on_target(x, target) for x in (program.keys(), program.variant_ids))
    start = time.perf_counter()
    if name == "init":
        lowered = jax.jit(jax.vmap(program.trainer.init)).lower(keys, variants)
    else:
        state = aot_kernels.on_target(program.state_shape(), target)
        chunk = program.config.chunk
        lowered = jax.jit(jax.vmap(lambda s, v: program.trainer.run_episodes(s, v, chunk)),
                          compiler_options=sharding.LOOP_COMPILER_OPTIONS).lower(state, variants)
    lowered_at = time.perf_counter()
    text = lowered.compile().as_text()
    return lowered_at - start, time.perf_counter() - lowered_at, text.count(TRITON)


def main(argv=None):
    args = parse_args(argv)
    target = aot_kernels.h100_sharding()
    rows = []
    for flags in args.flags:
        config = dataclasses.replace(train.PRESETS[args.preset], **FLAGS[flags])
        program = train.Program(config)
        for name in args.programs:
            lower_s, compile_s, kernels = compile_program(program, name, target)
            rows.append([args.preset, name, flags, kernels, f"{lower_s:.1f}", f"{compile_s:.1f}"])
            print(rows[-1], flush=True)
    table = _common.markdown_table(
        ["preset", "program", "fused kernels", "Pallas kernels in the program", "lowering (s)",
         "XLA compile for an H100 on the CPU (s)"], rows)
    print(table)
    notes = ("Deviceless ahead-of-time compiles for an NVIDIA H100 (`benchmarks/aot_compile.py`; nothing runs). "
             "fused kernels on: `--fused-update on --fused-step on` (train.FUSED_KERNELS). init: pretraining "
             "and the DDPG state; chunk: `--chunk` training episodes. The GPU's own compile also autotunes on "
             "the device and runs on another CPU, so only the ratio between rows carries over.")
    if not args.no_append:
        _common.append_results("The main job's programs compiled for an H100 without a GPU (benchmarks/aot_compile.py)",
                               _common.command_line(), table, notes)


if __name__ == "__main__":
    main()
