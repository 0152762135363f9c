"""Where a compiled call's GPU time goes: kernels' busy time against the wall, from a JAX trace.

    summary = profile_call(fn, *args, steps=400, folder="/tmp/trace")   # one traced call
    print(format_summary(summary))

`jax.profiler.trace(..., create_perfetto_trace=True)` writes a Perfetto JSON trace; this reads
the complete events ("ph": "X") of the GPU's processes (their process name names a GPU device;
of their stream tracks where the trace names its threads) and reports, per step: the kernels' summed time, the time at least one kernel ran (the union of
their intervals), the span from the first kernel's start to the last one's end, and the kernels
that took the most time in all. Summed > busy means kernels overlapped (concurrent streams);
span > busy means the GPU sat idle between kernels (launch latency, dependencies, host syncs).
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
from typing import Any


def _gpu_pids(events: list[dict]) -> set:
    pids = set()
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            name = str(e.get("args", {}).get("name", ""))
            if "GPU" in name.upper() and "HOST" not in name.upper():
                pids.add(e.get("pid"))
    return pids


def summarize(trace: dict, steps: int, top: int = 12) -> dict[str, Any]:
    """Summary of a Perfetto JSON trace's GPU kernels, per step of `steps` (see the module doc)."""
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    pids = _gpu_pids(events)
    # A GPU's process has a track per stream ("Stream #1(...)": the kernels) and summary tracks
    # ("XLA Modules", "XLA Ops": the same time again); the streams' where named so.
    streams = {(e.get("pid"), e.get("tid")) for e in events
               if e.get("ph") == "M" and e.get("name") == "thread_name" and e.get("pid") in pids
               and str(e.get("args", {}).get("name", "")).lower().startswith("stream")}
    kernels = [e for e in events if e.get("ph") == "X" and e.get("pid") in pids and float(e.get("dur", 0)) > 0
               and (not streams or (e.get("pid"), e.get("tid")) in streams)]
    if not kernels:
        return {"kernels": 0, "steps": steps}
    intervals = sorted((float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in kernels)
    busy, end = 0.0, -float("inf")
    for start, stop in intervals:
        if stop > end:
            busy += stop - max(start, end)
            end = stop
    by_name = collections.defaultdict(lambda: [0, 0.0])
    for e in kernels:
        by_name[e.get("name", "?")][0] += 1
        by_name[e["name"]][1] += float(e["dur"])
    ranked = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]
    return {
        "steps": steps,
        "kernels": len(kernels),
        "kernels_per_step": len(kernels) / steps,
        "summed_us_per_step": sum(float(e["dur"]) for e in kernels) / steps,
        "busy_us_per_step": busy / steps,
        "span_us_per_step": (intervals[-1][1] - intervals[0][0]) / steps,
        "top": [(name, count / steps, total / steps) for name, (count, total) in ranked],
        # Every kernel's launches and us per step (for `_hlo.profile_cost`).
        "by_name": {name: (count / steps, total / steps) for name, (count, total) in by_name.items()},
    }


def format_summary(summary: dict[str, Any]) -> str:
    if not summary.get("kernels"):
        return "profile: no GPU kernel events in the trace"
    lines = [f"profile per step ({summary['steps']} steps): {summary['kernels_per_step']:.1f} kernels, "
             f"summed {summary['summed_us_per_step']:.1f} us, busy {summary['busy_us_per_step']:.1f} us, "
             f"span {summary['span_us_per_step']:.1f} us (GPU idle {1 - summary['busy_us_per_step'] / summary['span_us_per_step']:.0%})",
             "  kernels with the most time (per step: count, us):"]
    lines += [f"    {count:6.2f} {total:8.2f}  {name[:100]}" for name, count, total in summary["top"]]
    return "\n".join(lines)


def profile_call(fn, *args, steps: int, folder: str) -> dict[str, Any]:
    """Runs `fn(*args)` once under the profiler (after the caller warmed it up) and summarizes."""
    import jax

    os.makedirs(folder, exist_ok=True)
    with jax.profiler.trace(folder, create_perfetto_trace=True):
        jax.block_until_ready(fn(*args))
    paths = sorted(glob.glob(os.path.join(folder, "**", "perfetto_trace.json.gz"), recursive=True), key=os.path.getmtime)
    if not paths:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {folder}")
    with gzip.open(paths[-1], "rt", encoding="utf-8") as f:
        return summarize(json.load(f), steps)
