"""Where one step of the training program goes: the environment's part, the DDPG update's part.

The training program's inner loop does, every step, (a) acting: the actor on s_t, the noise,
the arbitration env's step (Baxter FK and DLS, sub-policies, intent, simulated user) and (b)
one DDPG update on a batch from the replay buffer. On a GPU a sequential step costs about as
many microseconds as it launches kernels, so for each part, alone and together, this prints
the time per step and the kernels per loop iteration counted in the compiled HLO
(`benchmarks/_hlo.py`), vmapped over 1 and 12 programs (seeds).

    python benchmarks/step_breakdown.py [--programs 1 12] [--episodes 5] [--unroll 1] [--modes LHS CONCURRENT]
                                        [--fused off on packed] [--rows-per-program 16 32] [--num-warps 4]

`--modes`: XLA's command-buffer scheduling on a GPU (`sharding.LOOP_COMPILER_OPTIONS`, which the
training program uses, sets CONCURRENT; XLA's default is LHS, which chains the kernels); each
mode is compiled and timed in the same run. The CPU ignores it. `--fused`: `DDPGConfig.fused_update`
(`on`: the Pallas kernels of `arbjax.fused_update` on a CUDA GPU, at each `--rows-per-program`
(`FusedMLP.rows_per_program`; 0: the one-program kernel) and `--num-warps`; `off`: XLA's ops;
`packed`: XLA's ops on the kernels' flat matrices, one per net, on any platform),
each compiled and timed in the same run; where both run, the update part's final learner fields
of the two, from the same state and minibatches, are compared and their largest difference printed.

Parts, each one compiled `lax.scan` over `episodes x episode_length` steps:
- `full`: `Trainer.run_episodes` (acting + update per step, relabelling per episode);
- `acting`: actor + noise + `ArbitrationEnv.step` (no update);
- `update`: the update alone (no env; `ddpg.make_update`'s, or the fused kernel where `--fused
  on` picks it) on minibatches of the filled buffer drawn before the loop, as the training
  program draws an episode's.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp

try:
    from benchmarks import _common, _hlo, _profile, train_throughput
except ImportError:  # run as a script from the benchmarks folder
    import _common
    import _hlo
    import _profile
    import train_throughput

from arbjax import ddpg, sharding
from arbjax import env as env_lib
from arbjax import fused_update as fused_lib


def build(episodes: int, unroll: int, fused: str = "off", spec: dict | None = None, subpolicy_kernel: bool = False,
          fused_step: str = "off"):
    del subpolicy_kernel  # the sub-policy runs as XLA's ops on every platform
    arb, cfg, trainer, networks = train_throughput.setup(episodes, unroll, fused, spec, fused_step=fused_step)
    horizon = cfg.episode_length
    update = ddpg.make_update(cfg, networks)
    steps = episodes * horizon
    spec = networks.fused
    hyper = fused_lib.hyperparameters(spec, cfg)

    def fused_updates(state, index):
        # As ddpg.make_train_fns' fused path does: the learner packed, one kernel per update.
        def body(packed, rows):
            batch = ddpg.replay_buffer_gather(state.buffer, rows)
            inputs = fused_lib.minibatch_inputs(batch, cached_features=True)
            packed, metrics = fused_lib.update(spec, packed, inputs, batch.reward, batch.terminated, hyper, True,
                                               xla_ops=fused == "packed")
            return packed, metrics["critic_loss"]

        packed, loss = jax.lax.scan(body, fused_lib.pack(spec, state, arb.action_size), index, unroll=unroll)
        return fused_lib.unpack(spec, state, packed, arb.action_size), loss

    def xla_updates(state, index):
        def body(ts, rows):
            ts, metrics = update(ts, ddpg.replay_buffer_gather(ts.buffer, rows))
            return ts, metrics["critic_loss"]

        return jax.lax.scan(body, state, index, unroll=unroll)

    def full(state, variant):
        state, metrics = trainer.run_episodes(state, variant, episodes)
        return state, metrics["episode_length"]

    def acting(state, variant):
        del variant

        def body(carry, _):
            s, key = carry
            key, key_noise = jax.random.split(key)
            mu = networks.actor.apply(state.actor_params, s.obs)
            action = jnp.clip(mu + cfg.exploration_noise * jax.random.normal(key_noise, mu.shape), -1.0, 1.0)
            return (env_lib.hold_when_done(s, arb.step(s, action)), key), s.done

        key_reset, key = jax.random.split(state.key)
        (_, key), done = jax.lax.scan(body, (arb.reset(key_reset), key), None, length=steps, unroll=unroll)
        return state.replace(key=key), jnp.sum(1.0 - done)

    def update_only(state, variant):
        del variant
        # As the training program does: every step's minibatch drawn before the loop.
        key, key_batches = jax.random.split(state.key)
        index = ddpg.replay_buffer_indices(state.buffer, key_batches, (steps, cfg.batch_size))
        if fused == "off":
            state, loss = xla_updates(state, index)
        elif fused == "packed":
            state, loss = fused_updates(state, index)
        else:
            state, loss = jax.lax.platform_dependent(
                state, index, default=xla_updates, cuda=fused_updates)
        return state.replace(key=key), jnp.sum(jnp.isfinite(loss))

    return trainer, {"full": full, "acting": acting, "update": update_only}, horizon, steps


def critical_path_report(text: str, trip: int, summary: dict, top: int = 40) -> str:
    """The step loop's chain of dependent kernels that takes the longest, each kernel weighted by
    its mean time in the profile (`_hlo.profile_cost`): with the kernels of independent chains
    overlapping (CONCURRENT), this chain, not the kernels' sum, is what a step costs."""
    if not summary.get("by_name"):
        return "critical path: no kernels in the profile"
    cost = _hlo.profile_cost(summary["by_name"], text)
    computations = _hlo.parse_computations(text)
    length, chain = _hlo.critical_path(text, trip, cost)
    opcodes = {inst: (opcode, rest) for body in computations.values() for inst, opcode, rest in body}
    lines = [f"critical path weighted by the profile: {length:.1f} us per iteration over {len(chain)} kernels "
             f"(busy {summary['busy_us_per_step']:.1f} us per step):"]
    for inst, source in chain[:top]:
        opcode, rest = opcodes.get(inst, ("?", ""))
        lines.append(f"    {cost(inst, opcode, rest):7.2f}  {inst:36s} {_hlo.trace_name(inst, opcode, rest):28s} {source[-70:]}")
    return "\n".join(lines)


def measure(built, n, mode, fused, rows, finals, args):
    """Compiles and times every part for `n` programs, one scheduling mode and one fused_update value."""
    trainer, parts, horizon, steps = built
    options = {**sharding.LOOP_COMPILER_OPTIONS, "xla_gpu_command_buffer_scheduling_mode": mode}
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    variants = jnp.arange(n) % 2
    state = jax.jit(jax.vmap(trainer.init))(keys, variants)
    compiled_full = None
    for name in ["full"] + [p for p in args.parts if p != "full"]:
        t0 = time.perf_counter()
        compiled = jax.jit(jax.vmap(parts[name]), compiler_options=options).lower(state, variants).compile()
        compile_s = time.perf_counter() - t0
        if compiled_full is None:
            # Fill the buffer and leave the warm-up behind with one chunk of the full program.
            compiled_full = compiled
            state, _ = compiled_full(state, variants)
            if "full" not in args.parts:
                continue
        text = compiled.as_text()
        if args.save_hlo:
            os.makedirs(args.save_hlo, exist_ok=True)
            tag = "".join(c if c.isalnum() else "_" for c in fused).strip("_")
            with open(os.path.join(args.save_hlo, f"{name}_{n}_{mode}_{tag}.hlo.txt"), "w", encoding="utf-8") as f:
                f.write(text)
        per_iteration = _hlo.loop_kernels(text, steps if name != "full" else horizon)
        jax.block_until_ready(compiled(state, variants))
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(state, variants))
            times.append(time.perf_counter() - t0)
        seconds = sorted(times)[len(times) // 2]
        if args.profile:
            try:  # one more call under the profiler: the kernels' busy time against the wall
                summary = _profile.profile_call(compiled, state, variants, steps=steps,
                                                folder=os.path.join(args.profile, f"{name}_{n}_{fused}".replace(" ", "_")))
                print(f"{name}, {n} programs, {mode}, fused {fused}: " + _profile.format_summary(summary), flush=True)
                print(critical_path_report(text, steps if name != "full" else horizon, summary), flush=True)
            except Exception as err:  # noqa: BLE001 - the timing stands without it
                print(f"profile of {name} failed: {type(err).__name__}: {str(err)[:500]}", flush=True)
        if name == "update":
            finals[(n, mode, fused)] = (state, compiled(state, variants)[0])
        rows.append([name, n, mode, fused, f"{seconds / steps * 1e6:.1f}", per_iteration, f"{compile_s:.1f}"])
        print(rows[-1], flush=True)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--programs", type=int, nargs="+", default=[1, 12])
    parser.add_argument("--episodes", type=int, default=5, help="episodes per timed call")
    parser.add_argument("--unroll", type=int, default=1, help="unroll of every part's step scan")
    parser.add_argument("--parts", nargs="+", default=["full", "acting", "update"],
                        choices=["full", "acting", "update"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--modes", nargs="+", default=["CONCURRENT"], choices=["LHS", "CONCURRENT", "SERIALIZE"],
                        help="command-buffer scheduling modes to compile and time side by side (GPU)")
    parser.add_argument("--fused", nargs="+", default=["off"], choices=["off", "on", "packed"],
                        help="DDPGConfig.fused_update values to compile and time side by side")
    parser.add_argument("--rows-per-program", type=int, nargs="+", default=[fused_lib.DEFAULT_ROWS_PER_PROGRAM],
                        help="with --fused on: FusedMLP.rows_per_program values (0: one program per seed)")
    parser.add_argument("--num-warps", type=int, nargs="+", default=[4], help="with --fused on: FusedMLP.num_warps")
    parser.add_argument("--split-actor", nargs="+", default=["off"], choices=["on", "off"],
                        help="with --fused on: FusedMLP.split_actor (the actor's gradient as two kernels)")
    parser.add_argument("--acting", nargs="+", default=["on"], choices=["on", "off"],
                        help="with --fused on: FusedMLP.acting (acting's actor as one kernel, arbjax.fused_forward)")
    parser.add_argument("--subpolicy-kernel", nargs="+", default=["off"], choices=["off", "on", "fused"],
                        help="SubPolicy.kernel: the sub-policy network as one kernel on a GPU (fused: with "
                             "--fused on only)")
    parser.add_argument("--fused-step", nargs="+", default=["off"], choices=["off", "on"],
                        help="EnvConfig.fused_step: the env step's arm as one kernel on a GPU (arbjax.fused_env)")
    parser.add_argument("--save-hlo", default=None, help="folder to write each compiled program's HLO text to")
    parser.add_argument("--profile", default=None,
                        help="folder for a profiler trace of one more call of each part; prints the GPU kernels' "
                             "busy time per step against the wall (benchmarks/_profile.py)")
    parser.add_argument("--label", default="", help="a note for the table (e.g. the XLA flags of this run)")
    parser.add_argument("--no-append", action="store_true")
    args = parser.parse_args(argv)
    if min(args.programs) < 1 or args.episodes < 1 or args.unroll < 1 or args.repeats < 1:
        parser.error("--programs, --episodes, --unroll and --repeats must be >= 1")
    variants = []  # (label, DDPGConfig.fused_update, FusedMLP changes, SubPolicy.kernel)
    for sub_arg in args.subpolicy_kernel:
        for f in args.fused:
            sub = sub_arg == "on" or (sub_arg == "fused" and f == "on")
            tail = ", sub-policy kernel" if sub else ""
            if f in ("off", "packed"):
                variants.append((f + tail, f, None, sub))
                continue
            for r in args.rows_per_program:
                for w in args.num_warps:
                    for a in args.acting:
                        for split in args.split_actor:
                            acting = ", acting kernel" if a == "on" else ""
                            cut = ", actor split" if split == "on" else ""
                            label = f"on (rows {r or 'all, 1 program'}, {w} warps{cut}{acting}{tail})"
                            variants.append((label, "on", {"rows_per_program": r or None, "num_warps": w,
                                                           "acting": a == "on", "split_actor": split == "on"}, sub))
    variants = [(label + (", fused env step" if fs == "on" else ""), f, spec, sub, fs)
                for fs in args.fused_step for label, f, spec, sub in variants]
    variants = list(dict((v[0], v) for v in variants).values())  # (repeats dropped)
    built = {label: build(args.episodes, args.unroll, f, spec, sub, fs) for label, f, spec, sub, fs in variants}
    _, _, horizon, steps = built[variants[0][0]]
    rows, finals = [], {}
    for n, mode, fused in [(n, m, v[0]) for n in args.programs for m in args.modes for v in variants]:
        try:
            measure(built[fused], n, mode, fused, rows, finals, args)
        except Exception as err:  # noqa: BLE001 - a failed combination is reported, the others still run
            print(f"programs {n}, {mode}, fused {fused}: FAILED: {type(err).__name__}: {str(err)[:2000]}", flush=True)
            rows.append(["(all)", n, mode, fused, f"failed: {type(err).__name__}", "-", "-"])
    for (n, mode, fused), (start, final) in finals.items():
        if fused == "off" or (n, mode, "off") not in finals:
            continue
        other_start, other = finals[(n, mode, "off")]
        same_start = all(bool(jnp.all(a == b)) for a, b in zip(
            jax.tree.leaves(start.learner()), jax.tree.leaves(other_start.learner()), strict=True))
        diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(
            jax.tree.leaves(final.learner()), jax.tree.leaves(other.learner()), strict=True))
        scale = max(float(jnp.max(jnp.abs(b))) for b in jax.tree.leaves(other.learner()))
        print(f"update part, {n} programs, {mode}: fused {fused} vs off after {steps} updates from "
              f"{'the same' if same_start else 'DIFFERENT'} state: largest |difference| of the learner "
              f"fields {diff:.3g} (largest |value| {scale:.3g})", flush=True)
    table = _common.markdown_table(
        ["part", "programs (seeds)", "scheduling (GPU)", "fused_update", "us per step", "kernels per loop iteration (compiled HLO)", "compile (s)"], rows)
    print(table)
    flags = os.environ.get("XLA_FLAGS", "")
    notes = (f"{args.episodes} episodes x {horizon} steps per timed call, median of {args.repeats} after a warm-up "
             f"call; scan unroll {args.unroll}; batch 128; the paper's networks. 'kernels per loop iteration': "
             "non-bookkeeping instructions of the step loop's body in the compiled HLO (fusions, library calls, "
             "copies; branches counted at their largest), so with unroll k one iteration is k steps. "
             f"XLA_FLAGS: `{flags or '(none)'}`." + (f" {args.label}" if args.label else ""))
    if not args.no_append:
        _common.append_results("Step breakdown of the training program (benchmarks/step_breakdown.py)",
                               _common.command_line(), table, notes=notes)


if __name__ == "__main__":
    main()
