"""The evaluation program: compile time and rollout throughput of `evaluate.run_evaluation`.

One compiled, vmapped call rolls out evaluation users x methods x seeds x episodes (the
`paper` preset's sound protocol: 6 users x 4 methods x 12 seeds x 100 episodes = 28,800
rollouts of 80 steps). The actors here are freshly initialised (the program, not the policy,
is measured).

    python benchmarks/eval_throughput.py [--seeds 12] [--episodes 100 10]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

try:
    from benchmarks import _common
except ImportError:  # run as a script from the benchmarks folder
    import _common

from arbjax import env as env_lib
from arbjax import evaluate, subpolicy
from arbjax.task import arbitration, methods


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=12)
    parser.add_argument("--episodes", type=int, nargs="+", default=[100, 10], help="episodes per user and seed")
    parser.add_argument("--keep-trace", action="store_true", help="also return the per-step traces")
    parser.add_argument("--no-append", action="store_true")
    args = parser.parse_args(argv)
    if args.seeds < 1 or min(args.episodes) < 1:
        parser.error("--seeds and --episodes must be >= 1")
    env = env_lib.BaxterReach()
    eval_env = arbitration.ArbitrationEnv(env, subpolicy.load(None, env.config), user_names=arbitration.EVAL_USERS)
    variants = ("combined", "env")
    actor = arbitration.Actor()
    params = jax.vmap(lambda k: actor.init(k, jnp.zeros(eval_env.observation_size)))(
        jax.random.split(jax.random.PRNGKey(0), len(variants) * args.seeds))
    horizon = env.config.episode_length
    rows = []
    for episodes in args.episodes:
        clock = {}

        def listener(event, duration, **_):
            if event == "/jax/core/compile/backend_compile_duration":
                clock["compile"] = clock.get("compile", 0.0) + duration

        jax.monitoring.register_event_duration_secs_listener(listener)
        t0 = time.perf_counter()
        ev = evaluate.run_evaluation(eval_env, params, variants, arbitration.EVAL_USERS, methods.METHODS,
                                     args.seeds, episodes, jax.random.PRNGKey(1), keep_trace=args.keep_trace)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        ev = evaluate.run_evaluation(eval_env, params, variants, arbitration.EVAL_USERS, methods.METHODS,
                                     args.seeds, episodes, jax.random.PRNGKey(2), keep_trace=args.keep_trace)
        second = time.perf_counter() - t0
        jax.monitoring.clear_event_listeners()
        rollouts = len(arbitration.EVAL_USERS) * len(methods.METHODS) * args.seeds * episodes
        steps = float(ev.stats["steps"].sum())
        rows.append([rollouts, f"{clock.get('compile', float('nan')):.1f}", f"{first:.1f}", f"{second:.2f}",
                     _common.format_rate(rollouts * horizon / second), _common.format_rate(steps / second)])
        print(rows[-1], flush=True)
    table = _common.markdown_table(
        ["rollouts", "backend compile (s)", "first call, compile included (s)", "second call (s)",
         "scan steps/s", "episode steps/s (before the end)"], rows)
    print(table)
    if not args.no_append:
        _common.append_results(
            "Evaluation program (benchmarks/eval_throughput.py)", _common.command_line(), table,
            notes=f"evaluate.run_evaluation over {len(arbitration.EVAL_USERS)} users x {len(methods.METHODS)} "
                  f"methods x {args.seeds} seeds x episodes, {horizon}-step scans, freshly initialised actors; "
                  f"per-step traces {'kept' if args.keep_trace else 'dropped'}; a call includes the transfer "
                  "of the stats to the host.")


if __name__ == "__main__":
    main()
