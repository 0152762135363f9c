"""The training step's kernels on an H100, counted on a machine without a GPU.

On a GPU a step of the sequential DDPG loop costs about as many microseconds as the kernels it
launches (`benchmarks/step_breakdown.py`), so the kernel count of the compiled step is the
figure to cut. XLA can compile for a GPU it does not have (deviceless ahead-of-time
compilation: `jax.experimental.topologies.get_topology_desc` with a target description), so
this compiles `step_breakdown.py`'s parts for an H100 on the CPU and prints, for each, the
kernels per loop iteration and the longest chain of dependent ones (`benchmarks/_hlo.py`), the
same counts `step_breakdown.py` reads off a program compiled on the GPU. No time is measured:
that still needs the GPU.

Needs JAX's CUDA plugin of the installed JAX's version (its compiler; no CUDA driver, no GPU),
e.g. `pip install --no-deps "jax-cuda13-plugin==$V" "jax-cuda13-pjrt==$V"` with `V` the
output of `python -c "import jax; print(jax.__version__)"`, and a CUDA toolkit's `ptxas` on
the PATH for the Pallas kernels (`--fused on`). The plugin's CUDA-library version check is
skipped (no cuDNN is needed to compile these programs). The runtime stays on the CPU.

    python benchmarks/aot_kernels.py [--programs 12] [--parts full acting update] [--fused off packed on]
                                     [--subpolicy-kernel off on] [--fused-step off on] [--save-hlo DIR]

Checked against programs compiled on an H100 (jax 0.11.2; `benchmarks/results/hlo_h100_session7/`):
see `benchmarks/RESULTS.md`.
"""

from __future__ import annotations

import argparse
import itertools
import os
import time

# Before JAX loads its plugins: a CPU runtime, and the CUDA plugin registered without the check
# of CUDA libraries that compiling does not use.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_SKIP_CUDA_CONSTRAINTS_CHECK", "1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

try:  # noqa: E402
    from benchmarks import _common, _hlo, step_breakdown
except ImportError:  # run as a script from the benchmarks folder
    import _common
    import _hlo
    import step_breakdown

from arbjax import sharding  # noqa: E402

# The device description XLA compiles for: an H100 SXM (80 GB HBM3), as its CUDA runtime reports
# it (SM count, shared memory, registers, clock, bandwidth), compute capability 9.0.
H100_TARGET_CONFIG = """
gpu_device_info {
  threads_per_block_limit: 1024
  threads_per_warp: 32
  shared_memory_per_block: 49152
  shared_memory_per_core: 233472
  threads_per_core_limit: 2048
  core_count: 132
  fpus_per_core: 128
  block_dim_limit_x: 2147483647
  block_dim_limit_y: 65535
  block_dim_limit_z: 65535
  memory_bandwidth: 3352320000000
  l2_cache_size: 52428800
  clock_rate_ghz: 1.98
  device_memory_size: 84929347584
  shared_memory_per_block_optin: 232448
  cuda_compute_capability {
    major: 9
  }
  registers_per_core_limit: 65536
  registers_per_block_limit: 65536
}
platform_name: "CUDA"
dnn_version_info {
  major: 9
  minor: 7
}
runtime_version {
  major: 13
  minor: 0
  patch: 0
}
device_description_str: "NVIDIA H100 80GB HBM3"
"""

INSTALL_HINT = ('pip install --no-deps "jax-cuda13-plugin=={v}" "jax-cuda13-pjrt=={v}" '
                '(or the cuda12 pair), the JAX version installed')


def h100_sharding() -> jax.sharding.NamedSharding:
    """A replicated sharding on one compile-only H100 (no GPU needed); a clear error without the plugin."""
    from jax.experimental import topologies

    try:
        topology = topologies.get_topology_desc(platform="cuda", target_config=H100_TARGET_CONFIG, topology="1x1x1")
    except Exception as err:  # noqa: BLE001 - re-raised with what to install
        raise RuntimeError(f"aot_kernels: no compile-only CUDA target ({type(err).__name__}: {err}); it needs "
                           f"JAX's CUDA plugin: {INSTALL_HINT.format(v=jax.__version__)}") from err
    mesh = topologies.make_mesh(topology, (1,), ("device",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def on_target(tree, target: jax.sharding.Sharding):
    """The shapes and dtypes of ``tree``'s arrays, placed on ``target`` (for ``lower``)."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=target), tree)


def count_part(built, name: str, programs: int, target, mode: str = "CONCURRENT", save_hlo: str | None = None,
               tag: str = "", unroll: int = 1, extra_options: dict | None = None) -> tuple[int, int, float]:
    """(kernels per loop iteration, critical-path kernels, compile seconds) of one part for
    ``target``; with the step scan unrolled ``unroll`` times an iteration is that many steps."""
    trainer, parts, horizon, steps = built
    keys = jax.random.split(jax.random.PRNGKey(0), programs)
    variants = jnp.arange(programs) % 2
    state = jax.eval_shape(jax.vmap(trainer.init), keys, variants)
    state, variants = on_target(state, target), on_target(jax.eval_shape(lambda: variants), target)
    options = {**sharding.LOOP_COMPILER_OPTIONS, "xla_gpu_command_buffer_scheduling_mode": mode, **(extra_options or {})}
    start = time.perf_counter()
    text = jax.jit(jax.vmap(parts[name]), compiler_options=options).lower(state, variants).compile().as_text()
    seconds = time.perf_counter() - start
    if save_hlo:
        os.makedirs(save_hlo, exist_ok=True)
        with open(os.path.join(save_hlo, f"{name}_{programs}_{tag}.hlo.txt"), "w", encoding="utf-8") as f:
            f.write(text)
    trip = (steps if name != "full" else horizon) // unroll
    return _hlo.loop_kernels(text, trip), _hlo.critical_path(text, trip)[0], seconds


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--programs", type=int, nargs="+", default=[12])
    parser.add_argument("--parts", nargs="+", default=["full", "acting", "update"],
                        choices=["full", "acting", "update"])
    parser.add_argument("--fused", nargs="+", default=["off", "packed", "on"], choices=["off", "on", "packed"],
                        help="DDPGConfig.fused_update values (on: step_breakdown's default kernels, acting kernel)")
    parser.add_argument("--subpolicy-kernel", nargs="+", default=["off"], choices=["off", "on"])
    parser.add_argument("--fused-step", nargs="+", default=["off"], choices=["off", "on"],
                        help="EnvConfig.fused_step (the env step's arm as one kernel, arbjax.fused_env)")
    parser.add_argument("--split-actor", nargs="+", default=["off"], choices=["off", "on"],
                        help="with --fused on: FusedMLP.split_actor")
    parser.add_argument("--modes", nargs="+", default=["CONCURRENT"], choices=["LHS", "CONCURRENT", "SERIALIZE"])
    parser.add_argument("--unroll", type=int, nargs="+", default=[1],
                        help="unroll of every part's step scan (DDPGConfig.unroll); must divide the episode length")
    parser.add_argument("--compiler-option", action="append", default=[], metavar="NAME=VALUE",
                        help="an XLA option for every program (e.g. xla_gpu_enable_triton_gemm=false); repeatable")
    parser.add_argument("--save-hlo", default=None, help="folder to write each compiled program's HLO text to")
    parser.add_argument("--label", default="", help="a note for the table (e.g. the change being counted)")
    parser.add_argument("--no-append", action="store_true")
    args = parser.parse_args(argv)
    if min(args.programs) < 1 or min(args.unroll) < 1:
        parser.error("--programs and --unroll must be >= 1")
    extra = {}
    for option in args.compiler_option:
        name, sep, value = option.partition("=")
        if not sep or not name:
            parser.error(f"--compiler-option {option!r}: expected NAME=VALUE")
        extra[name] = {"true": True, "false": False}.get(value.lower(), value)
    target = h100_sharding()
    rows = []
    combos = [(sub, fused, unroll, split, fs) for sub, fused, unroll, split, fs
              in itertools.product(args.subpolicy_kernel, args.fused, args.unroll, args.split_actor, args.fused_step)
              if fused == "on" or split == "off"]
    for sub, fused, unroll, split, fs in combos:
        label = fused + (", actor split" if split == "on" else "") + (", sub-policy kernel" if sub == "on" else "") + (
            ", fused env step" if fs == "on" else "") + (f", unroll {unroll}" if unroll > 1 else "")
        built = step_breakdown.build(1, unroll, fused, {"split_actor": True} if split == "on" else None, sub == "on",
                                     fs)
        if built[2] % unroll:
            parser.error(f"--unroll {unroll} does not divide the episode length {built[2]}")
        for n, mode, name in itertools.product(args.programs, args.modes, args.parts):
            tag = "".join(c if c.isalnum() else "_" for c in f"{label}_{mode}")
            try:
                kernels, chain, seconds = count_part(built, name, n, target, mode, args.save_hlo, tag, unroll, extra)
            except Exception as err:  # noqa: BLE001 - a failed combination is reported, the others still run
                print(f"{name}, {n} programs, {label}: FAILED: {type(err).__name__}: {str(err)[:2000]}", flush=True)
                rows.append([name, n, mode, label, f"failed: {type(err).__name__}", "-", "-", "-"])
                continue
            per_step = f"{kernels / unroll:.1f}" if unroll > 1 else kernels
            rows.append([name, n, mode, label, kernels, per_step, chain, f"{seconds:.1f}"])
            print(rows[-1], flush=True)
    table = _common.markdown_table(
        ["part", "programs (seeds)", "scheduling", "fused_update", "H100 kernels per loop iteration",
         "per step", "longest dependent chain (kernels, one iteration)", "compile on the CPU (s)"], rows)
    print(table)
    notes = ("Compiled for an NVIDIA H100 80GB HBM3 (compute capability 9.0) on this CPU machine, with no GPU: "
             "deviceless ahead-of-time compilation through JAX's CUDA plugin (`benchmarks/aot_kernels.py`). "
             "Kernels are counted as `step_breakdown.py` counts them; nothing is timed. "
             "The paper's networks, batch 128. "
             + (f"Compiler options: {', '.join(args.compiler_option)}. " if args.compiler_option else "")
             + args.label).strip()
    if not args.no_append:
        _common.append_results("H100 kernels per step, compiled without a GPU (benchmarks/aot_kernels.py)",
                               _common.command_line(), table, notes)


if __name__ == "__main__":
    main()
