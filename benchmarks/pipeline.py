"""The `paper` preset end to end, every stage timed, with cold and warm compilation.

Stages, in order, each feeding the next:

1. dataset: `rrt_dataset.generate` of `--num-trajectories` kept RRT -> Gauss-Newton trajectories;
2. sub-policy: `subpolicy.train` (imitation) on the dataset's samples, saved for stage 3;
3. pretraining: `train.Program(paper preset, that sub-policy).initial_state()` (Sec. IV-F
   pretraining of every seed x reward variant, one compiled call);
4. training: `program.run_chunk` until the preset's episodes are done;
5. evaluation: `evaluate.run_evaluation` over the evaluation users x methods x seeds x episodes.

The pipeline runs in two processes, one after the other, that share a fresh JAX persistent
compilation cache (`jax_compilation_cache_dir`, `jax_persistent_cache_min_compile_time_secs=0`):
the first compiles everything (cold) and fills the cache, the second runs the same stages and
loads every program from it (warm; skip it with `--no-warm`). Per stage each process records the
wall time and the compile time: the union of the time spans of JAX's tracing, lowering and
backend-compile (or cache-load) events (`jax.monitoring`), so nested jits are not counted
twice. Also the peak device memory so far (`memory_stats()["peak_bytes_in_use"]`; n/a on CPU)
and the process's peak resident host memory. Usage:

    python benchmarks/pipeline.py                 # the paper sizes (for a GPU)
    python benchmarks/pipeline.py --small         # a CPU smoke run, minutes
"""

from __future__ import annotations

import argparse
import json
import pathlib
import resource
import subprocess
import sys
import tempfile
import time

try:
    from benchmarks import _common
except ImportError:  # run as a script from the benchmarks folder
    import _common

STAGES = ("dataset", "subpolicy", "pretrain", "train", "eval")
STAGE_LABELS = {"dataset": "dataset (rrt_dataset.generate)", "subpolicy": "sub-policy imitation (subpolicy.train)",
                "pretrain": "pretraining (Program.initial_state)", "train": "training (Program.run_chunk)",
                "eval": "evaluation (evaluate.run_evaluation)"}
# --small: sizes for a CPU smoke run; any flag given explicitly wins.
SMALL = {"num_trajectories": 32, "dataset_batch": 32, "subpolicy_steps": 1000, "seeds": 2, "episodes": 4,
         "chunk": 2, "warmup_episodes": 2, "pretrain_episodes": 4, "pretrain_steps": 100, "eval_episodes": 4}


class CompileClock:
    """Sums the wall time JAX spends tracing, lowering and compiling (impure: a listener).

    Overlapping spans (a jit traced inside another's trace) count once: the clock keeps the
    union of the spans it has seen since `reset`.
    """

    EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
              "/jax/core/compile/backend_compile_duration")

    def __init__(self):
        import jax

        self.spans: list[tuple[float, float]] = []
        self.counts = {"hits": 0, "misses": 0}
        jax.monitoring.register_event_time_span_listener(self._span)
        jax.monitoring.register_event_listener(self._event)

    def _span(self, event, start, end, **kwargs):
        if event in self.EVENTS:
            self.spans.append((start, end))

    def _event(self, event, **kwargs):
        if event == "/jax/compilation_cache/cache_hits":
            self.counts["hits"] += 1
        elif event == "/jax/compilation_cache/cache_misses":
            self.counts["misses"] += 1

    def reset(self) -> None:
        self.spans = []
        self.counts = {"hits": 0, "misses": 0}

    def seconds(self) -> float:
        total, last = 0.0, float("-inf")
        for start, end in sorted(self.spans):
            if end > last:
                total += end - max(start, last)
                last = end
        return total


def memory() -> dict[str, float | None]:
    import jax

    stats = jax.devices()[0].memory_stats()
    peak = None if not stats or "peak_bytes_in_use" not in stats else stats["peak_bytes_in_use"] / 2**30
    return {"device_peak_gib": peak, "host_peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}


def child(args) -> int:
    """One process running every stage (impure); writes its record to `--record`."""
    import jax

    jax.config.update("jax_compilation_cache_dir", str(args.cache_dir))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    import numpy as np

    from arbjax import env as env_lib
    from arbjax import evaluate, rrt_dataset, subpolicy, train
    from arbjax.rrt_dataset.__main__ import default_batch_size
    from arbjax.run import folder as runs
    from arbjax.task import arbitration, methods

    overrides = {k: getattr(args, k) for k in ("seeds", "chunk", "pretrain_episodes", "pretrain_steps", "eval_episodes")
                 if getattr(args, k) is not None}
    paper = train.PRESETS["paper"]
    ddpg = paper.ddpg.replace(**{name: getattr(args, arg) for name, arg in (
        ("num_episodes", "episodes"), ("warmup_episodes", "warmup_episodes")) if getattr(args, arg) is not None})
    config = paper.replace(seed=args.seed, ddpg=ddpg, **overrides).validate()  # fail before any stage
    clock = CompileClock()
    record = {"device": _common.device_description(), "stages": {}, "chunks_s": []}

    def stage(name, fn, size):
        clock.reset()
        start = time.perf_counter()
        out = fn()
        wall = time.perf_counter() - start
        record["stages"][name] = {"wall_s": wall, "compile_s": clock.seconds(), "size": size, **clock.counts,
                                  **memory()}
        print(f"[{args.role}] {name}: {wall:.1f} s (compile {clock.seconds():.1f} s) {clock.counts}", flush=True)
        return out

    work = pathlib.Path(args.work_dir)
    env = env_lib.BaxterReach()
    batch = default_batch_size() if args.dataset_batch is None else args.dataset_batch
    data_config = rrt_dataset.DatasetConfig(batch_size=batch)
    data = stage("dataset", lambda: rrt_dataset.generate(env, jax.random.PRNGKey(args.seed), args.num_trajectories,
                                                         data_config, seed=args.seed),
                 f"{args.num_trajectories:,} trajectories, batch {batch:,}")
    record["dataset_samples"] = int(data.length.sum())

    sub_config = subpolicy.default_config().replace(steps=args.subpolicy_steps, seed=args.seed)
    policy, sub_metrics = stage("subpolicy", lambda: subpolicy.train(data.samples(), env.config, sub_config),
                                f"{args.subpolicy_steps:,} steps, batch {sub_config.batch_size}, "
                                f"{record['dataset_samples']:,} samples")
    record["subpolicy_heldout_mse"] = sub_metrics["heldout_mse"]
    policy_dir = subpolicy.save(policy, work / f"subpolicy_{args.role}", sub_metrics, overwrite=True)

    config = config.replace(subpolicy=str(policy_dir))
    flat = config.flat()
    record["train_config"] = {k: flat[k] for k in ("seeds", "variants", "episodes", "chunk", "warmup_episodes",
                                                   "pretrain_episodes", "pretrain_steps", "eval_episodes")}
    agents = config.seeds * len(config.variants)

    def pretrain():
        program = train.Program(config)
        return program, jax.block_until_ready(program.initial_state())

    program, state = stage("pretrain", pretrain, f"{agents} agents ({config.seeds} seeds x {len(config.variants)} "
                                                  f"variants), {config.pretrain_episodes} rollouts, "
                                                  f"{config.pretrain_steps} steps per stage")

    def run_training():
        s, successes = state, []
        for _ in range(config.ddpg.num_episodes // config.chunk):
            start = time.perf_counter()
            s, metrics = program.run_chunk(s, program.variant_ids)
            metrics = jax.device_get(metrics)
            record["chunks_s"].append(time.perf_counter() - start)
            successes.append(runs.success_of(metrics))
        return s, np.concatenate(successes, axis=1)

    state, successes = stage("train", run_training, f"{agents} agents x {config.ddpg.num_episodes} episodes "
                                                    f"(chunks of {config.chunk})")
    record["train_env_steps"] = int(np.asarray(state.env_steps).sum())
    record["train_success_last_chunk"] = float(successes[:, -config.chunk:].mean())

    def run_eval():
        eval_env = program.arbitration_env(arbitration.EVAL_USERS)
        return evaluate.run_evaluation(eval_env, state.actor_params, config.variants, arbitration.EVAL_USERS,
                                       methods.METHODS, config.seeds, config.eval_episodes,
                                       jax.random.PRNGKey(1234), keep_trace=False)

    ev = stage("eval", run_eval, f"{len(arbitration.EVAL_USERS)} users x {len(methods.METHODS)} methods x "
                                 f"{config.seeds} seeds x {config.eval_episodes} episodes")
    record["eval_success"] = {m: float(ev.stats["success"][:, i].mean()) for i, m in enumerate(ev.methods)}
    pathlib.Path(args.record).write_text(json.dumps(record, indent=2))
    return 0


def _gib(x: float | None) -> str:
    return "n/a on CPU" if x is None else f"{x:.2f}"


def report(args, cold: dict, warm: dict | None) -> None:
    """Prints the table and records it (benchmarks/results, README.md; impure)."""
    rows = []
    for name in STAGES:
        c, w = cold["stages"][name], (warm or {}).get("stages", {}).get(name)
        rows.append([STAGE_LABELS[name], c["size"], f"{c['wall_s']:.1f}", f"{c['compile_s']:.1f}",
                     f"{w['wall_s']:.1f}" if w else "-", f"{w['compile_s']:.1f}" if w else "-",
                     f"{w['hits']}/{w['misses']}" if w else "-", _gib(c["device_peak_gib"]),
                     f"{c['host_peak_rss_gib']:.2f}"])
    total = lambda rec, key: sum(s[key] for s in rec["stages"].values())  # noqa: E731
    rows.append(["total", "", f"{total(cold, 'wall_s'):.1f}", f"{total(cold, 'compile_s'):.1f}",
                 f"{total(warm, 'wall_s'):.1f}" if warm else "-", f"{total(warm, 'compile_s'):.1f}" if warm else "-",
                 "", "", ""])
    headers = ["stage", "size", "wall, cold (s)", "compile, cold (s)", "wall, warm (s)", "compile, warm (s)",
               "warm cache hits/misses", "peak device memory so far (GiB)", "peak host RSS so far (GiB)"]
    table = _common.markdown_table(headers, rows)
    print(table)
    chunks = cold["chunks_s"]
    later = f"{sum(chunks[1:]) / len(chunks[1:]):.2f} s" if len(chunks) > 1 else "-"
    cfg = cold["train_config"]
    success = ", ".join(f"{m} {v:.2f}" for m, v in cold["eval_success"].items())
    notes = (
        f"`paper` preset{' scaled down by --small' if args.small else ''}: {cfg['seeds']} seeds x "
        f"{len(cfg['variants'])} variants, {cfg['episodes']} episodes in chunks of {cfg['chunk']}, pretraining "
        f"{cfg['pretrain_episodes']} rollouts / {cfg['pretrain_steps']} steps, {cfg['eval_episodes']} eval episodes "
        "per seed and user. Cold: a process with an empty persistent compilation cache; warm: a second process "
        "reading the cache the first wrote. Compile = time inside JAX tracing, lowering and XLA compilation "
        "(or cache loading), as the union of `jax.monitoring` time spans; wall includes it. Training, cold "
        f"process: first chunk {chunks[0]:.2f} s (with its compile), later chunks {later} each. "
        f"Dataset: {cold['dataset_samples']:,} samples; sub-policy held-out MSE {cold['subpolicy_heldout_mse']:.4f} "
        f"(normalised action); training: {cold['train_env_steps']:,} env steps over all agents, success in the "
        f"last chunk {cold['train_success_last_chunk']:.2f}; evaluation success by method: {success}."
        + (" With --small these are smoke-test sizes: the figures time the pipeline, they say nothing about "
           "learning." if args.small else ""))
    if not args.no_append:
        path = _common.append_results("Paper pipeline end to end (benchmarks/pipeline.py)", _common.command_line(),
                                      table, notes=notes)
        print(f"appended to {path}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help=f"CPU smoke sizes: {SMALL}")
    parser.add_argument("--num-trajectories", type=int, default=None, help="dataset size (default 24000)")
    parser.add_argument("--dataset-batch", type=int, default=None,
                        help="problems per compiled dataset call (default: 256 on CPU, 8192 otherwise)")
    parser.add_argument("--subpolicy-steps", type=int, default=None, help="imitation steps (default 20000)")
    parser.add_argument("--seeds", type=int, default=None, help="training seeds (paper preset: 12)")
    parser.add_argument("--episodes", type=int, default=None, help="training episodes (paper preset: 200)")
    parser.add_argument("--chunk", type=int, default=None, help="episodes per compiled call (paper preset: 20)")
    parser.add_argument("--warmup-episodes", type=int, default=None, help="(paper preset: 5)")
    parser.add_argument("--pretrain-episodes", type=int, default=None, help="(paper preset: 64)")
    parser.add_argument("--pretrain-steps", type=int, default=None, help="(paper preset: 2000)")
    parser.add_argument("--eval-episodes", type=int, default=None, help="per seed and user (paper preset: 100)")
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed of every stage (default 0)")
    parser.add_argument("--cache-dir", default=None, help="persistent compilation cache (default: a fresh temp dir; give an empty one, or "
                             "the 'cold' figures are warm)")
    parser.add_argument("--no-warm", action="store_true", help="skip the second (warm-cache) process")
    parser.add_argument("--no-append", action="store_true", help="print only, record nothing (benchmarks/results, README.md)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--role", default="cold", help=argparse.SUPPRESS)
    parser.add_argument("--record", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--work-dir", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.small:
        for name, value in SMALL.items():
            if getattr(args, name) is None:
                setattr(args, name, value)
    if args.num_trajectories is None:
        args.num_trajectories = 24000
    if args.subpolicy_steps is None:
        args.subpolicy_steps = 20000
    if args.child:
        return child(args)

    # The parent never starts a JAX backend before the children are done (on a GPU it would
    # hold the memory they need).
    with tempfile.TemporaryDirectory(prefix="arbjax_pipeline_") as tmp:
        tmp = pathlib.Path(tmp)
        cache = pathlib.Path(args.cache_dir) if args.cache_dir else tmp / "jax_cache"
        forwarded = [a for a in (argv if argv is not None else sys.argv[1:]) if a not in ("--no-append", "--no-warm")]
        records = {}
        for role in ("cold",) if args.no_warm else ("cold", "warm"):
            record = tmp / f"{role}.json"
            cmd = [sys.executable, str(pathlib.Path(__file__).resolve()), *forwarded, "--child", "--role", role,
                   "--record", str(record), "--work-dir", str(tmp), "--cache-dir", str(cache)]
            subprocess.run(cmd, check=True)
            records[role] = json.loads(record.read_text())
    report(args, records["cold"], records.get("warm"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
