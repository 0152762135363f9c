"""Training throughput of the arbitration program against the number of devices.

Builds the training program as `arbjax.train.Program` does (BaxterReach, the packaged
sub-policy, `ArbitrationEnv`, `learning.make_trainer` with a small DDPG config) and times one
call of `--episodes` training episodes for every program, sharded over 1, 2, 4, 8 devices
(those available) with `arbjax.sharding.sharded_vmap`:

- weak scaling: `--per-device` programs per device, so the programs grow with the devices; ideal
  is a constant time per call (program-episodes per second growing with the devices);
- strong scaling: `--programs` programs whatever the device count (padded to a multiple of it,
  the padding's work counted as waste); ideal is the time per call falling as 1 / devices.

Programs alternate the reward variants (combined, env) and each has its own key. The initial
states (pretraining included) are computed once, untimed, and sliced for each row; the timed
call is the median of `--repeats` calls after one warm-up call that also compiles.

    python benchmarks/scaling.py                                  # GPUs: all of them
    XLA_FLAGS=--xla_force_host_platform_device_count=4 python benchmarks/scaling.py \\
        --per-device 1 --programs 3 --episodes 1 --pretrain-episodes 2 --pretrain-steps 20 \\
        --batch-size 32 --buffer-size 2000                                       # CPU check
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(1, str(Path(__file__).resolve().parents[1]))

from _common import append_results, command_line, format_rate, markdown_table, time_fn  # noqa: E402

from arbjax import env as env_lib  # noqa: E402
from arbjax import sharding, subpolicy  # noqa: E402
from arbjax.run.program import TASK_DDPG
from arbjax.task import (
    arbitration,  # noqa: E402
    learning,
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", default=None,
                        help="comma-separated device counts (default: 1, 2, 4, 8 up to those available)")
    parser.add_argument("--per-device", type=int, default=4, help="programs per device, weak scaling")
    parser.add_argument("--programs", type=int, default=None,
                        help="programs for strong scaling (default: --per-device x the most devices)")
    parser.add_argument("--episodes", type=int, default=2, help="training episodes per timed call")
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--buffer-size", type=int, default=20_000)
    parser.add_argument("--pretrain-episodes", type=int, default=4)
    parser.add_argument("--pretrain-steps", type=int, default=100)
    parser.add_argument("--unroll", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per row")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-append", action="store_true", help="print only; record nothing (benchmarks/results, README.md)")
    args = parser.parse_args(argv)
    available = len(jax.devices())
    if args.devices is None:
        args.devices = [d for d in (1, 2, 4, 8) if d <= available]
    else:
        args.devices = [int(d) for d in args.devices.split(",") if d]
    for d in args.devices:
        sharding.make_mesh(d)  # names a bad count before anything is built
    for name in ("per_device", "episodes", "repeats"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')}={getattr(args, name)}: must be >= 1")
    args.programs = args.per_device * max(args.devices) if args.programs is None else args.programs
    if args.programs < 1:
        parser.error(f"--programs={args.programs}: must be >= 1")
    return args


def build_trainer(args: argparse.Namespace) -> tuple[learning.Trainer, int]:
    """The trainer of `train.Program`, with the benchmark's small DDPG and pretraining settings."""
    env = env_lib.BaxterReach()
    policy = subpolicy.load(None, env.config)
    arb_env = arbitration.ArbitrationEnv(env, policy)
    config = TASK_DDPG.replace(episode_length=env.config.episode_length,
        num_episodes=args.episodes, warmup_episodes=1, actor_delay_episodes=0, batch_size=args.batch_size,
        buffer_size=args.buffer_size, unroll=args.unroll)
    pretrain = learning.PretrainConfig(episodes=args.pretrain_episodes, head_steps=args.pretrain_steps,
                                          actor_steps=args.pretrain_steps)
    return learning.make_trainer(arb_env, config, pretrain), env.config.episode_length


def time_chunks(trainer, args, num_devices: int, state, variants) -> tuple[float, float]:
    """Median seconds of one call and mean env steps per call, the state carried from call to
    call as in `train.main` (so it stays on the devices, gathered only where padding needs it)."""
    mesh = sharding.make_mesh(num_devices)
    run = sharding.sharded_vmap(lambda s, v: trainer.run_episodes(s, v, args.episodes), mesh)
    carry, steps = [jax.block_until_ready(run(state, variants)[0])], []  # compiles; places the state

    def chunk():
        carry[0], metrics = run(carry[0], variants)
        steps.append(metrics["episode_length"])
        return carry[0], metrics

    seconds = time_fn(chunk, repeats=args.repeats, warmup=0)
    return seconds, float(sum(int(jnp.sum(s)) for s in steps)) / len(steps)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    trainer, episode_length = build_trainer(args)
    most = max(args.programs, args.per_device * max(args.devices))
    base = jax.random.PRNGKey(args.seed)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(most))
    variants = jnp.arange(most, dtype=jnp.int32) % len(arbitration.VARIANTS)
    print(f"{most} initial states (pretraining, untimed) ...", flush=True)
    states = jax.block_until_ready(jax.jit(jax.vmap(trainer.init))(keys, variants))

    rows, seconds = [], {}
    for scaling in ("weak", "strong"):
        for d in args.devices:
            p = args.per_device * d if scaling == "weak" else args.programs
            if (d, p) not in seconds:
                seconds[d, p] = time_chunks(trainer, args, d, jax.tree.map(lambda x, p=p: x[:p], states),
                                            variants[:p])
                print(f"{scaling}: {d} device(s), {p} programs: {seconds[d, p][0]:.3f} s", flush=True)
            t, steps = seconds[d, p]
            padded = -(-p // d) * d
            t1, _ = seconds[1, args.per_device if scaling == "weak" else args.programs]
            # Weak: the ideal keeps the time per call; strong: the ideal divides it by d.
            efficiency = t1 / t if scaling == "weak" else t1 / (d * t)
            rows.append([scaling, d, p if padded == p else f"{p} (+{padded - p} pad)", f"{t:.3f}",
                         f"{p * args.episodes / t:.2f}", format_rate(steps / t), f"{efficiency:.2f}"])

    table = markdown_table(["scaling", "devices", "programs", "s per call", "seed-episodes/s",
                            "env steps/s", "efficiency"], rows)
    print()
    print(table)
    if not args.no_append:
        notes = (
            f"One call = {args.episodes} training episode(s) of up to {episode_length} steps for every "
            f"program (DDPG batch {args.batch_size}, buffer {args.buffer_size}, unroll {args.unroll}; "
            f"pretraining untimed), median of {args.repeats} calls after a compiling warm-up. "
            "A program is one (seed, reward variant) pair; 'seed-episodes/s' = programs x episodes "
            "per call / s per call. Efficiency: weak t(1) / t(d), strong t(1) / (d t(d)); 1.00 is "
            "ideal. 'env steps/s' counts the steps of the real programs only; padding programs "
            "(repeats of the last one) are work thrown away."
        )
        if jax.devices()[0].platform == "cpu" and len(jax.devices()) > 1:
            notes += (
                f" CPU devices forced with XLA_FLAGS=--xla_force_host_platform_device_count="
                f"{len(jax.devices())} share the host's cores (see Device): a speed-up needs idle cores, "
                "which a small program leaves (XLA runs its matrix products on one core at a time)."
            )
        command = command_line()
        if os.environ.get("XLA_FLAGS"):
            command = f"XLA_FLAGS={os.environ['XLA_FLAGS']} {command}"
        path = append_results("Multi-device scaling of the training program", command, table, notes)
        print(f"\nappended to {path}")


if __name__ == "__main__":
    main()
