"""The fused update's two Triton kernels side by side, as Pallas lowers them for a CUDA GPU.

    python benchmarks/triton_ir.py [--rows-per-program 16] [--save DIR]

Lowers one row-parallel update of the paper's networks (`arbjax.fused_update`, one seed) for
CUDA on any machine (no GPU needed: `lower(lowering_platforms=("cuda",))`), with Pallas' debug
print of each kernel's Triton IR, and prints per kernel its products (`tt.dot`), transposes,
loads and reductions, then whether the actor kernel's critic forward pass (from its first
load of a 128-wide critic block to the reduction that gives Q) occurs line for line, SSA names
aside, in the critic kernel, which computes the same pass on the target critic. On an H100
the actor kernel took 146 us for that pass and the critic kernel 22 us for all of its work
(`benchmarks/RESULTS.md`, session 8): identical IR means the difference is Triton's code
generation. `--save`: write each kernel's IR there.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import sys
import tempfile
from pathlib import Path

import jax

sys.path.insert(1, str(Path(__file__).resolve().parents[1]))
sys.path.insert(1, str(Path(__file__).resolve().parent))

import update_throughput  # noqa: E402
from jax.experimental import pallas as pl  # noqa: E402

from arbjax import fused_update as fu  # noqa: E402


def kernel_modules(rows: int) -> dict[str, str]:
    """{kernel name: its Triton IR} of one update, lowered for CUDA."""
    config, networks, state, data, reward, terminated = update_throughput.setup(1, 1, 128)
    one = lambda tree: jax.tree.map(lambda x: x[0], tree)  # noqa: E731
    fn = update_throughput.fused_run(config, networks, 4, 0, rows)
    original = pl.pallas_call

    def debug_call(*args, **kwargs):
        return original(*args, **{**kwargs, "debug": True})

    # The IR is printed by MLIR to the process' stdout (file descriptor 1), not sys.stdout.
    fu.pl.pallas_call = debug_call
    sys.stdout.flush()
    saved = os.dup(1)
    with tempfile.TemporaryFile(mode="w+") as captured:
        os.dup2(captured.fileno(), 1)
        try:
            with contextlib.redirect_stdout(captured):
                jax.jit(fn).trace(one(state), one(data), reward[0], terminated[0]).lower(lowering_platforms=("cuda",))
                sys.stdout.flush()
        finally:
            os.dup2(saved, 1)
            os.close(saved)
            fu.pl.pallas_call = original
        captured.seek(0)
        text = captured.read()
    modules, name, lines = {}, None, []
    for line in text.splitlines():
        start = re.match(r"module @(\w+) \{", line)
        if start:
            name, lines = start.group(1), [line]
        elif name is not None:
            lines.append(line)
            if line.startswith("}"):
                modules[name] = "\n".join(lines)
                name = None
    return modules


def normalized(ir: str) -> list[str]:
    """The IR's op lines with SSA names, locations and debug names taken out."""
    lines = []
    for line in ir.splitlines():
        line = re.sub(r"%[\w]+", "%v", line)
        line = re.sub(r"#loc\d*|loc\([^)]*\)|\"[\w:]+\"(?=\(|$)|\[unknown\]", "", line).strip()
        if line and not line.startswith("}"):
            lines.append(line)
    return lines


def critic_forward_block(lines: list[str]) -> list[str]:
    """The lines from the first load of a (rows, 128) block to the first reduction after it."""
    start = next(i for i, line in enumerate(lines) if "tt.load" in line and "x128x!tt.ptr<f32>" in line)
    stop = next(i for i in range(start, len(lines)) if "tt.reduce" in lines[i])
    return lines[start:stop + 1]


def contains(haystack: list[str], needle: list[str]) -> bool:
    n = len(needle)
    return any(haystack[i:i + n] == needle for i in range(len(haystack) - n + 1))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows-per-program", type=int, default=16)
    parser.add_argument("--save", default=None, help="folder to write each kernel's Triton IR to")
    args = parser.parse_args(argv)
    modules = kernel_modules(args.rows_per_program)
    if set(modules) != {"ddpg_critic_rows", "ddpg_actor_rows"}:
        raise SystemExit(f"expected the two row-parallel kernels, got {sorted(modules)}")
    for name, ir in sorted(modules.items()):
        ops = {"tt.dot": "tt.dot ", "tt.trans": "tt.trans ", "tt.load": "tt.load ", "tt.reduce": '"tt.reduce"',
               "tt.store": "tt.store "}
        counts = ", ".join(f"{label} {ir.count(text)}" for label, text in ops.items())
        print(f"{name}: {len(normalized(ir))} op lines; {counts}")
        if args.save:
            os.makedirs(args.save, exist_ok=True)
            Path(args.save, f"{name}.ttir").write_text(ir + "\n")
    actor, critic = normalized(modules["ddpg_actor_rows"]), normalized(modules["ddpg_critic_rows"])
    block = critic_forward_block(actor)
    same = contains(critic, block)
    print(f"the actor kernel's critic forward pass ({len(block)} op lines, "
          f"{sum('tt.dot' in line for line in block)} products): "
          + ("the same lines occur in the critic kernel" if same else "NOT found line for line in the critic kernel"))
    return same


if __name__ == "__main__":
    main()
