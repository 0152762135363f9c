"""One DDPG update of the paper's networks: XLA's ops against the fused Pallas kernel.

Times a compiled `lax.scan` of `--updates` updates (`ddpg.make_update`'s, and
`arbjax.fused_update.update` at each `--num-warps` and `--row-blocks`), vmapped over `--seeds` seeds, on random
minibatches already on the device (batch 128, the paper's networks with cached head
features), and prints each one's time per update, its compile time and, for the kernel, the
largest difference of its learner fields from XLA's after all the updates and both final
critic losses. The kernel runs on CUDA GPUs only (elsewhere its rows are skipped).

    python benchmarks/update_throughput.py [--seeds 12] [--updates 400] [--num-warps 4 8] [--row-blocks 0 32]
                                           [--rows-per-program 16 32]

`--rows-per-program`: the row-parallel kernels (`FusedMLP.rows_per_program`, a grid of programs
per seed, XLA's Adam between); `--row-blocks`: the one-program kernel's `FusedMLP.row_block`
(0: the whole minibatch at once).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(1, str(Path(__file__).resolve().parents[1]))

from _common import append_results, command_line, markdown_table  # noqa: E402

from arbjax import arbitration, ddpg, sharding  # noqa: E402
from arbjax import fused_update as fu  # noqa: E402


def setup(seeds: int, updates: int, batch: int):
    config = arbitration.default_ddpg_config(80).replace(batch_size=batch)
    networks = arbitration.make_networks(config, 17)

    def state_of(key):
        k_actor, k_critic = jax.random.split(key)
        actor, critic = networks.actor.init(k_actor), networks.critic.init(k_critic)
        return ddpg.TrainState(
            actor_params=actor, critic_params=critic, target_actor_params=actor, target_critic_params=critic,
            actor_opt_state=networks.actor_optimizer.init(actor), critic_opt_state=networks.critic_optimizer.init(critic),
            buffer=jnp.zeros(()), key=key, episode=jnp.int32(0), env_steps=jnp.int32(0), num_updates=jnp.int32(0))

    state = jax.vmap(state_of)(jax.random.split(jax.random.PRNGKey(0), seeds))
    keys = jax.random.split(jax.random.PRNGKey(1), 7)
    # x_a, x_a', x_c, x_c' (the heads' 4 features), the action; reward; terminated.
    data = tuple(jax.random.normal(keys[i], (seeds, updates, batch, n)) for i, n in enumerate((4, 4, 4, 4, 2)))
    reward = jax.random.normal(keys[5], (seeds, updates, batch))
    terminated = (jax.random.uniform(keys[6], (seeds, updates, batch)) < 0.05).astype(jnp.float32)
    return config, networks, state, data, reward, terminated


def xla_run(config, networks):
    update = ddpg.make_update(config, networks)

    def run(state, data, reward, terminated):
        def body(ts, x):
            (xa, xa_next, xc, xc_next, action), r, d = x
            batch = ddpg.Transition(obs=None, action=action, reward=r, next_obs=None, terminated=d, truncated=None,
                                    valid=None, features=(xa, xc), next_features=(xa_next, xc_next))
            ts, metrics = update(ts, batch, True)
            return ts, metrics["critic_loss"]

        return jax.lax.scan(body, state, (data, reward, terminated))

    return run


def fused_run(config, networks, num_warps: int, row_block: int, rows_per_program: int = 0,
              reload_weights: bool = True):
    spec = dataclasses.replace(networks.fused, num_warps=num_warps, row_block=row_block or None,
                               rows_per_program=rows_per_program or None, reload_weights=reload_weights)
    hyper = fu.hyperparameters(spec, config)

    def run(state, data, reward, terminated):
        def body(packed, x):
            inputs, r, d = x
            packed, metrics = fu.update(spec, packed, tuple(fu.pad_inputs(v) for v in inputs), r, d, hyper, True)
            return packed, metrics["critic_loss"]

        packed, loss = jax.lax.scan(body, fu.pack(spec, state, 2), (data, reward, terminated))
        return fu.unpack(spec, state, packed, 2), loss

    return run


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=12)
    parser.add_argument("--updates", type=int, default=400, help="updates per timed call")
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--num-warps", type=int, nargs="+", default=[4, 8])
    parser.add_argument("--row-blocks", type=int, nargs="*", default=[0, 32],
                        help="the one-program kernel's FusedMLP.row_block values (0: the whole batch)")
    parser.add_argument("--rows-per-program", type=int, nargs="*", default=[16, 32],
                        help="the row-parallel kernels' FusedMLP.rows_per_program values (0: none)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-append", action="store_true")
    args = parser.parse_args(argv)
    if min(args.seeds, args.updates, args.repeats) < 1 or not fu.supports_batch(args.batch):
        parser.error("--seeds, --updates, --repeats >= 1 and --batch a power of two >= 16")
    config, networks, state, data, reward, terminated = setup(args.seeds, args.updates, args.batch)
    runs = [("XLA ops (ddpg.make_update)", "-", "-", xla_run(config, networks))]
    if jax.default_backend() == "gpu":
        runs += [(f"row-parallel kernels, {r} rows per program", w, "-", fused_run(config, networks, w, 0, r))
                 for r in args.rows_per_program if r for w in args.num_warps]
        runs += [("one-program kernel", w, r or "whole batch", fused_run(config, networks, w, r))
                 for r in args.row_blocks for w in args.num_warps]
    else:
        print("not a GPU: the fused kernel's rows are skipped (it runs on CUDA GPUs)")
    rows, outputs = [], {}
    for name, warps, row_block, fn in runs:
        t0 = time.perf_counter()
        try:
            compiled = jax.jit(jax.vmap(fn), compiler_options=dict(sharding.LOOP_COMPILER_OPTIONS)).lower(
                state, data, reward, terminated).compile()
        except Exception as err:  # noqa: BLE001 - a failing variant is reported, the others still run
            print(f"{name}, {warps} warps, row block {row_block}: FAILED: {type(err).__name__}: {str(err)[:1500]}",
                  flush=True)
            continue
        compile_s = time.perf_counter() - t0
        outputs[(name, warps, row_block)] = jax.block_until_ready(compiled(state, data, reward, terminated))
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(state, data, reward, terminated))
            times.append(time.perf_counter() - t0)
        rows.append([name, warps, row_block, f"{min(times) / args.updates * 1e6:.1f}", f"{compile_s:.1f}"])
        print(rows[-1], flush=True)
    reference = outputs[(runs[0][0], "-", "-")]
    for row, (final, loss) in zip(rows, outputs.values(), strict=True):
        diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(
            jax.tree.leaves(final.learner()), jax.tree.leaves(reference[0].learner()), strict=True))
        row += [f"{diff:.3g}", f"{float(loss[:, -1].mean()):.4f}"]
    table = markdown_table(["update", "Triton warps", "row block", f"us per update ({args.seeds} seeds)", "compile (s)",
                            "largest |learner difference| from XLA's", "final critic loss (mean over seeds)"], rows)
    print(table)
    notes = (f"{args.updates} updates per timed call (a compiled `lax.scan`, vmapped over {args.seeds} seeds), best "
             f"of {args.repeats}; batch {args.batch}; the paper's networks (actor 4 -> 3 x 16 -> 2, critic "
             "[4 features, 2 action] -> 2 x 128 -> 1, cached head features). The one-program kernel: one Pallas "
             "(Triton) program per seed, the whole update on one SM; the row-parallel kernels: two Pallas calls of "
             "batch / rows programs per seed (the critic's gradient, then the actor's), XLA's sums, Adam and Polyak "
             "steps between and after.")
    if not args.no_append:
        append_results("One DDPG update: XLA's ops vs the fused kernel (benchmarks/update_throughput.py)",
                       command_line(), table, notes=notes)


if __name__ == "__main__":
    main()
