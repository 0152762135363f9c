"""Decision-point tests per second against batch size, for both modality methods.

Times `jax.jit(vonmises.is_decision_point)` (FVMM construction from G sub-policy actions and
scores, the grid density and the modality test) on random states already on the device, with
`block_until_ready` after warm-up; reports the median of several repeats. Prints a table and
records it (benchmarks/results, benchmarks/README.md).

    python benchmarks/vonmises_throughput.py                    # CPU: batches up to 128K
    python benchmarks/vonmises_throughput.py --max-batch 1048576  # GPU default is 1M anyway
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

# Run as `python benchmarks/<script>.py`: the script's folder is on sys.path (for _common),
# the repository root may not be (for arbjax, when it is not installed).
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))

from _common import append_results, command_line, format_rate, markdown_table, time_fn  # noqa: E402

from arbjax import vonmises  # noqa: E402

BATCHES = (1, 1024, 16384, 131072, 1048576)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--max-batch",
        type=int,
        default=None,
        help="largest batch to time (default: 131072 on CPU, 1048576 on accelerators)",
    )
    parser.add_argument("--goals", type=int, default=3, help="number of goals G (default 3)")
    parser.add_argument(
        "--num-angles", type=int, default=None, help="grid size K (default: the config default)"
    )
    parser.add_argument("--repeats", type=int, default=10, help="timed calls per point")
    parser.add_argument("--warmup", type=int, default=2, help="untimed calls per point")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-append", action="store_true", help="print only; record nothing (benchmarks/results, README.md)")
    return parser.parse_args(argv)


def random_states(key: jax.Array, batch: int, goals: int) -> tuple[jax.Array, jax.Array]:
    """Sub-policy actions (batch, G, 2), standard normal, and Dirichlet(1) scores (batch, G)."""
    key_actions, key_scores = jax.random.split(key)
    actions = jax.random.normal(key_actions, (batch, goals, 2), jnp.float32)
    scores = jax.random.dirichlet(key_scores, jnp.ones((goals,), jnp.float32), (batch,))
    return actions, scores


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    platform = jax.devices()[0].platform
    max_batch = args.max_batch or (131072 if platform == "cpu" else 1048576)
    batches = sorted({b for b in BATCHES if b <= max_batch} | {max_batch})
    config = vonmises.default_config()
    if args.num_angles is not None:
        config = dataclasses.replace(config, num_angles=args.num_angles)
    methods = vonmises.METHODS
    test = jax.jit(vonmises.is_decision_point)

    rows = []
    key = jax.random.key(args.seed)
    for batch in batches:
        key, key_batch = jax.random.split(key)
        actions, scores = random_states(key_batch, batch, args.goals)
        row = [f"{batch:,}"]
        for method in methods:
            method_config = dataclasses.replace(config, method=method)
            seconds = time_fn(test, actions, scores, method_config, repeats=args.repeats, warmup=args.warmup)
            fraction = float(jnp.mean(test(actions, scores, method_config)))
            row += [format_rate(batch / seconds), f"{seconds * 1e6:,.1f}", f"{fraction:.2f}"]
        rows.append(row)
        print(" | ".join(row), flush=True)

    headers = ["batch"]
    for method in methods:
        headers += [f"{method} tests/s", f"{method} us/call", f"{method} multimodal"]
    table = markdown_table(headers, rows)
    print()
    print(table)
    if not args.no_append:
        notes = (
            f"G = {args.goals} goals, K = {config.num_angles} grid angles, float32; "
            f"median of {args.repeats} calls after {args.warmup} warm-up calls. "
            "'multimodal' is the fraction of the random states (normal actions, Dirichlet(1) "
            "scores) called decision points."
        )
        path = append_results("vonmises decision-point throughput", command_line(), table, notes)
        print(f"\nappended to {path}")


if __name__ == "__main__":
    main()
