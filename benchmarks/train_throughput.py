"""Training throughput: environment steps with DDPG updates per second, and compile times.

The arbitration training program (env + sub-policies + intent + user + decision-point test +
one DDPG update per step, hindsight relabelling per episode), vmapped over 1, 12 and 256
programs (seeds), timed per chunk of episodes after compilation; plus compile time cold and
with JAX's persistent compilation cache (a second process reading the cache).

    python benchmarks/train_throughput.py [--programs 1 12 256] [--episodes 10] [--buffer-size 20000]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp

try:
    from benchmarks import _common
except ImportError:  # run as a script from the benchmarks folder
    import _common

from arbjax import compilation, sharding, subpolicy
from arbjax import env as env_lib
from arbjax.run.program import TASK_DDPG
from arbjax.task import arbitration, learning


def setup(episodes: int, unroll: int, buffer_size: int = 20_000):
    """The benchmarked training program: (arbitration env, DDPG config, trainer, networks). One
    warm-up episode, batch 128, a short pretraining (untimed)."""
    env = env_lib.BaxterReach()
    arb = arbitration.ArbitrationEnv(env, subpolicy.load(None, env.config))
    cfg = TASK_DDPG.replace(episode_length=env.config.episode_length,
        num_episodes=episodes, warmup_episodes=1, actor_delay_episodes=0, batch_size=128, buffer_size=buffer_size,
        unroll=unroll)
    networks = arbitration.make_networks(cfg, arb.observation_size)
    trainer = learning.make_trainer(arb, cfg, learning.PretrainConfig(episodes=4, head_steps=50, actor_steps=50),
                                       networks=networks)
    return arb, cfg, trainer, networks


def build(programs: int, episodes: int, unroll: int, buffer_size: int = 20_000):
    arb, _, trainer, _ = setup(episodes, unroll, buffer_size)
    env = arb.env
    keys = jax.random.split(jax.random.PRNGKey(0), programs)
    variants = jnp.arange(programs) % 2
    init = jax.jit(jax.vmap(trainer.init), compiler_options=dict(compilation.COMPILER_OPTIONS))
    run = jax.jit(jax.vmap(lambda s, v: trainer.run_episodes(s, v, episodes)),
                  compiler_options=dict(sharding.LOOP_COMPILER_OPTIONS))
    return init, run, keys, variants, env.config.episode_length


def lower_run(run, state, variants):
    """`run` lowered as the main job lowers its training chunk: threefry as XLA ops on a GPU
    (`compilation.prng_lowering`), where `main`'s `compilation.configure()` gives the rest the
    main job's one-kernel form."""
    with compilation.prng_lowering(False):
        return run.lower(state, variants)


def compile_seconds(programs: int, episodes: int, unroll: int, buffer_size: int = 20_000) -> float:
    init, run, keys, variants, _ = build(programs, episodes, unroll, buffer_size)
    state = init(keys, variants)
    start = time.perf_counter()
    compilation.compile_lowered(lower_run(run, state, variants))
    return time.perf_counter() - start


def time_chunks(compiled, state, variants, repeats: int):
    """(the seconds of each of `repeats` chunks after a first one, the last state, its metrics).
    The first chunk warms up and fills the replay buffer; each chunk goes on from the last."""
    state, metrics = compiled(state, variants)
    jax.block_until_ready(metrics)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        state, metrics = compiled(state, variants)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - start)
    return times, state, metrics


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--programs", type=int, nargs="+", default=[1, 12, 256])
    parser.add_argument("--episodes", type=int, default=10, help="episodes per timed chunk")
    parser.add_argument("--unroll", type=int, default=1)
    parser.add_argument("--buffer-size", type=int, default=20_000, help="each program's replay buffer (transitions)")
    parser.add_argument("--compile-only", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--no-append", action="store_true")
    args = parser.parse_args(argv)
    compilation.configure()  # the main job's compile settings
    if args.compile_only:  # child process for the persistent-cache measurement
        print(json.dumps({"compile_s": compile_seconds(args.programs[0], args.episodes, args.unroll, args.buffer_size)}))
        return
    rows = []
    for n in args.programs:
        init, run, keys, variants, horizon = build(n, args.episodes, args.unroll, args.buffer_size)
        state = init(keys, variants)
        t0 = time.perf_counter()
        compiled = compilation.compile_lowered(lower_run(run, state, variants))
        compile_s = time.perf_counter() - t0
        times, state, metrics = time_chunks(compiled, state, variants, 3)
        seconds = sorted(times)[1]
        steps = float(jnp.sum(metrics["episode_length"]))
        scan_steps = n and args.episodes * horizon
        rows.append([n, f"{compile_s:.1f}", _common.format_rate(steps / seconds),
                     f"{seconds / scan_steps * 1e6:.1f}", f"{seconds / args.episodes * 1e3:.1f}"])
        print(rows[-1], flush=True)

    # Compile time cold vs warm, through the persistent cache, in fresh processes.
    cache = tempfile.mkdtemp(prefix="arbjax-jax-cache-")
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
           "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1"}
    child = [sys.executable, os.path.abspath(__file__), "--compile-only", "--programs", "12",
             "--episodes", str(args.episodes), "--unroll", str(args.unroll), "--buffer-size", str(args.buffer_size)]
    cold = json.loads(subprocess.run(child, env=env, capture_output=True, text=True, check=True).stdout.splitlines()[-1])
    warm = json.loads(subprocess.run(child, env=env, capture_output=True, text=True, check=True).stdout.splitlines()[-1])
    table = _common.markdown_table(
        ["programs (seeds)", "compile (s)", "env-steps/s with updates", "us per scan step", "ms per episode"], rows)
    cache_table = _common.markdown_table(
        ["12 programs, run chunk", "compile (s)"],
        [["cold (empty persistent cache)", f"{cold['compile_s']:.1f}"],
         ["warm (persistent cache)", f"{warm['compile_s']:.1f}"]])
    print(table)
    print(cache_table)
    if not args.no_append:
        _common.append_results(
            "Training throughput (benchmarks/train_throughput.py)", _common.command_line(),
            table + "\n\n" + cache_table,
            notes=f"{args.episodes} episodes of {horizon} steps per timed chunk, one DDPG update (batch 128, a "
                  f"buffer of {args.buffer_size:,} transitions) "
                  "per environment step, programs alternate the two reward variants; median of 3 chunks "
                  "after a first chunk.")


if __name__ == "__main__":
    main()
