"""The DDPG update's Pallas kernels on an H100: registers, stack and spills, from ptxas, without a GPU.

Each kernel is compiled for an H100 on this machine (`aot_kernels.py`'s deviceless target),
XLA dumps the PTX it hands to ptxas, and `ptxas -arch=sm_90a -v` (a CUDA toolkit's, on the
PATH) reports what a GPU would run: registers per thread, the stack frame and the bytes spilled
to local memory per thread. The kernels: the row-parallel update's critic and actor kernels
(`fused_update`, whole) and the actor kernel cut short after each of its parts
(`kernel_profile.actor_cut_run`, `kernel_profile.ACTOR_CUTS`), at each `--num-warps`.

    python benchmarks/aot_ptxas.py [--num-warps 4 8] [--cuts 1 2 3] [--rows-per-program 16]

Needs what `aot_kernels.py` needs (JAX's CUDA plugin) and `ptxas`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import shutil
import subprocess
import sys
import tempfile

# Run as a script, before JAX starts: XLA writes every compiled module's PTX to _DUMP. (Imported,
# for its parser, it leaves XLA's flags alone.)
_DUMP = tempfile.mkdtemp(prefix="arbjax_ptx_") if __name__ == "__main__" else None
if _DUMP:
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --xla_dump_to={_DUMP}").strip()

import jax  # noqa: E402

try:  # noqa: E402
    from benchmarks import _common, aot_kernels, kernel_profile, step_breakdown, update_throughput
except ImportError:  # run as a script from the benchmarks folder
    import _common
    import aot_kernels
    import kernel_profile
    import step_breakdown
    import update_throughput

_INFO = re.compile(r"(\d+) bytes stack frame, (\d+) bytes spill stores, (\d+) bytes spill loads")
_REGS = re.compile(r"Used (\d+) registers")


def ptxas_report(ptxas: str, ptx_file: str, entry: str, opt: int = 3) -> dict[str, int]:
    """{registers, stack, spill_stores, spill_loads} of `entry` in `ptx_file` (bytes per thread),
    compiled at ptxas' `-O{opt}` (XLA's: 3; 0 with `--xla_gpu_disable_gpuasm_optimizations`)."""
    out = subprocess.run([ptxas, "-arch=sm_90a", "-v", f"-O{opt}", ptx_file, "-o", os.devnull], capture_output=True,
                         text=True, timeout=600)
    if out.returncode != 0:
        raise RuntimeError(f"ptxas failed on {ptx_file}: {out.stderr[-1000:]}")
    return parse_report(out.stderr + out.stdout, entry)


def parse_report(text: str, entry: str) -> dict[str, int]:
    """`ptxas -v`'s figures for `entry` from its output `text`."""
    start = text.find(f"Compiling entry function '{entry}'")
    if start < 0:
        raise RuntimeError(f"ptxas: no entry {entry!r} in its output")
    block = text[start:]
    info, regs = _INFO.search(block), _REGS.search(block)
    if not (info and regs):
        raise RuntimeError(f"ptxas: no register or stack report for {entry!r}: {block[:500]}")
    return {"registers": int(regs.group(1)), "stack": int(info.group(1)), "spill_stores": int(info.group(2)),
            "spill_loads": int(info.group(3))}


def _dumped() -> set[str]:
    return {f for f in os.listdir(_DUMP) if f.endswith(".ptx")}


def compile_and_report(ptxas: str, compile_fn, entries: tuple[str, ...], opts: tuple[int, ...] = (3,)
                       ) -> list[list[dict[str, int]]]:
    """Compiles (`compile_fn()`), then ptxas' report of each entry from the PTX the compile dumped,
    at each `-O` level of `opts` (per entry, a report per level)."""
    before = _dumped()
    compile_fn()
    texts = {}
    for f in sorted(_dumped() - before):
        with open(os.path.join(_DUMP, f), encoding="utf-8") as handle:
            texts[f] = handle.read()
    reports = []
    for entry in entries:
        found = [f for f, text in texts.items() if f".entry {entry}(" in text]
        if not found:
            raise RuntimeError(f"no dumped PTX defines {entry!r} (dumped: {sorted(texts)[:10]})")
        reports.append([ptxas_report(ptxas, os.path.join(_DUMP, found[0]), entry, o) for o in opts])
    return reports


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-warps", type=int, nargs="+", default=[4, 8])
    parser.add_argument("--cuts", type=int, nargs="*", default=[1, 2, 3],
                        help=f"actor kernel cut after part k: {dict(enumerate(kernel_profile.ACTOR_CUTS))}")
    parser.add_argument("--rows-per-program", type=int, default=16)
    parser.add_argument("--opt-levels", type=int, nargs="+", default=[3], choices=[0, 1, 2, 3],
                        help="ptxas -O levels to report (XLA runs 3)")
    parser.add_argument("--split-actor", action="store_true",
                        help="also FusedMLP.split_actor's two actor kernels")
    parser.add_argument("--no-append", action="store_true")
    args = parser.parse_args(argv)
    if _DUMP is None:
        sys.exit("aot_ptxas: run it as a script (XLA's dump folder is set before JAX starts)")
    ptxas = shutil.which("ptxas")
    if ptxas is None:
        sys.exit("aot_ptxas: no ptxas on the PATH (a CUDA toolkit's bin folder)")
    target = aot_kernels.h100_sharding()
    rows, opts = [], tuple(args.opt_levels)

    def record(whats, warps, entries, compile_fn):
        for what, by_opt in zip(whats, compile_and_report(ptxas, compile_fn, entries, opts), strict=True):
            for o, r in zip(opts, by_opt, strict=True):
                rows.append([what, warps, f"-O{o}", r["registers"], r["stack"], r["spill_stores"], r["spill_loads"]])
                print(rows[-1], flush=True)

    _, networks, state, data, _, _ = update_throughput.setup(12, 2, 128)
    shapes = aot_kernels.on_target(jax.eval_shape(lambda: (state, data)), target)
    for warps in args.num_warps:
        spec = {"rows_per_program": args.rows_per_program, "num_warps": warps, "acting": False}
        built = step_breakdown.build(1, 1, "on", spec)
        record(("update: critic kernel (whole)", "update: actor kernel (whole)"), warps,
               ("ddpg_critic_rows", "ddpg_actor_rows"), lambda b=built: aot_kernels.count_part(b, "update", 12, target))
        if args.split_actor:
            built = step_breakdown.build(1, 1, "on", {**spec, "split_actor": True})
            record(("update, split actor: dL/da kernel", "update, split actor: actor backward kernel"), warps,
                   ("ddpg_actor_dq", "ddpg_actor_back"),
                   lambda b=built: aot_kernels.count_part(b, "update", 12, target))
        cut_networks = dataclasses.replace(networks, fused=dataclasses.replace(networks.fused, num_warps=warps))
        for cut in args.cuts:
            fn = kernel_profile.actor_cut_run(cut_networks, args.rows_per_program, True, cut, False)
            record((f"actor kernel to '{kernel_profile.ACTOR_CUTS[cut]}'",), warps, ("ddpg_actor_cut",),
                   lambda fn=fn: jax.jit(jax.vmap(fn)).lower(*shapes).compile())
    table = _common.markdown_table(
        ["kernel", "warps", "ptxas", "registers per thread", "stack frame (bytes per thread)", "spill stores (bytes)",
         "spill loads (bytes)"], rows)
    print(table)
    version = subprocess.run([ptxas, "--version"], capture_output=True, text=True).stdout.strip().splitlines()[-1]
    notes = (f"Compiled for an NVIDIA H100 (sm_90a) on this CPU machine, no GPU (`aot_kernels.py`'s target); "
             f"ptxas: {version}. 12 seeds, batch 128, {args.rows_per_program} rows per program, the paper's networks.")
    if not args.no_append:
        _common.append_results("Pallas update kernels' registers and spills for an H100 (benchmarks/aot_ptxas.py)",
                               _common.command_line(), table, notes)


if __name__ == "__main__":
    main()
