"""Counting the kernels of a compiled XLA program from its HLO text (pure string parsing).

On a GPU every instruction of a compiled computation that is not bookkeeping (parameters,
tuples, bitcasts, constants, control flow) is one kernel launch or library call: a fusion,
a cuBLAS custom-call, a copy, a standalone reduce. Inside a `lax.scan` those launches repeat
every iteration, so the count per iteration of a loop is what bounds a sequential program's
step time when each kernel's work is tiny. On the CPU the same count measures the program's
granularity (each instruction is a call of compiled code).

    text = jax.jit(f).lower(*args).compile().as_text()
    loop_kernels(text, trip_count=80)   # kernels per iteration of the 80-step loops
"""

from __future__ import annotations

import re

# Instructions that launch nothing: data-flow bookkeeping and control flow (whose bodies are
# counted where they are called).
_FREE = frozenset({
    "parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "opt-barrier",
    "add-dependency", "partition-id", "replica-id", "domain", "while", "conditional", "call",
    "get-dimension-size", "iota",
})
_HEADER = re.compile(r"^(?:ENTRY )?%([^\s(]+) \(.*\{\s*$")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%([^\s=]+) = .*? ([a-z][a-z0-9-]*)\((.*)$")
_TRIP = re.compile(r'"known_trip_count":\{"n":"(\d+)"')


def parse_computations(text: str) -> dict[str, list[tuple[str, str, str]]]:
    """{computation name: [(instruction name, opcode, rest of the line)]} of an HLO module."""
    computations: dict[str, list[tuple[str, str, str]]] = {}
    current = None
    for line in text.splitlines():
        if current is None:
            match = _HEADER.match(line)
            if match:
                current = match.group(1)
                computations[current] = []
            continue
        if line.strip() == "}":
            current = None
            continue
        match = _INSTRUCTION.match(line)
        if match:
            computations[current].append((match.group(1), match.group(2), match.group(3)))
    if not computations:
        raise ValueError("no HLO computations found in the text")
    return computations


def _called(rest: str, attribute: str) -> list[str]:
    match = re.search(attribute + r"=\{?([^}]*?)\}?(?:,\s*[a-z_-]+=|$)", rest)
    if not match:
        return []
    return [name.strip().lstrip("%") for name in match.group(1).split(",") if name.strip()]


def kernels(computations: dict, name: str, _memo: dict | None = None) -> int:
    """Kernels one execution of computation `name` launches: its non-bookkeeping instructions,
    plus, recursively, a while's body and condition times its known trip count (once if
    unknown), the largest branch of a conditional, and called computations."""
    memo = {} if _memo is None else _memo
    if name in memo:
        return memo[name]
    memo[name] = sum(_instruction_kernels(computations, opcode, rest, memo)
                     for _, opcode, rest in computations[name])
    return memo[name]


def _instruction_kernels(computations: dict, opcode: str, rest: str, memo: dict) -> int:
    """Kernels one instruction launches (see `kernels`): 0 for bookkeeping, 1 for a kernel, the
    called computations' counts for a while (times its trip count), conditional or call."""
    return _instruction_cost(computations, "", opcode, rest, memo, None)


def _instruction_cost(computations: dict, inst: str, opcode: str, rest: str, memo: dict, cost) -> float:
    """`_instruction_kernels` with each kernel weighted by `cost(instruction, opcode, rest)`
    (1 each where `cost` is None); nested loops, branches and calls by their kernels' costs."""
    def nested(name: str) -> float:
        key = (name, cost is None)
        if key not in memo:
            memo[key] = sum(_instruction_cost(computations, i, o, r, memo, cost) for i, o, r in computations[name])
        return memo[key]

    if opcode == "while":
        trip = _TRIP.search(rest)
        n = int(trip.group(1)) if trip else 1
        return n * sum(nested(c) for c in _called(rest, "body") + _called(rest, "condition"))
    if opcode == "conditional":
        branches = _called(rest, "branch_computations") or (
            _called(rest, "true_computation") + _called(rest, "false_computation"))
        own = 1 if cost is None else cost(inst, opcode, rest)
        return own + max((nested(c) for c in branches), default=0)
    if opcode == "call":
        return sum(nested(c) for c in _called(rest, "to_apply"))
    if opcode in _FREE:
        return 0
    return 1 if cost is None else cost(inst, opcode, rest)


def loop_kernels(text: str, trip_count: int) -> int:
    """Kernels per iteration of the loops with known trip count `trip_count` (their body and
    condition, nested loops and branches included); the largest if several, 0 if none."""
    computations = parse_computations(text)
    counts = []
    for instructions in computations.values():
        for _, opcode, rest in instructions:
            trip = _TRIP.search(rest) if opcode == "while" else None
            if trip and int(trip.group(1)) == trip_count:
                counts.append(sum(kernels(computations, c, {})
                                  for c in _called(rest, "body") + _called(rest, "condition")))
    return max(counts, default=0)


def entry_kernels(text: str) -> int:
    """Kernels one call of the whole program launches (loops counted trip-count times)."""
    computations = parse_computations(text)
    entry = next((m.group(1) for line in text.splitlines() if (m := re.match(r"^ENTRY %([^\s(]+)", line))), None)
    if entry is None:
        raise ValueError("no ENTRY computation in the HLO text")
    return kernels(computations, entry)


_OPERAND = re.compile(r"%([^\s,(){}=]+)")


def _largest_loop_body(computations: dict, trip_count: int) -> list[str]:
    best, best_count = [], -1
    for instructions in computations.values():
        for _, opcode, rest in instructions:
            trip = _TRIP.search(rest) if opcode == "while" else None
            if trip and int(trip.group(1)) == trip_count:
                count = sum(kernels(computations, c, {}) for c in _called(rest, "body"))
                if count > best_count:
                    best, best_count = _called(rest, "body"), count
    return best


def critical_path(text: str, trip_count: int, cost=None) -> tuple[float, list[tuple[str, str]]]:
    """The longest chain of dependent kernels in one iteration of the largest loop with known
    trip count `trip_count`: (its length, [(instruction name, op_name)] along it). With `cost`
    (`cost(instruction, opcode, rest of its line) -> us`, e.g. `profile_cost`'s), the chain
    whose kernels take the longest in all, and its length in that unit.

    Where a GPU runs the loop body as a CUDA graph whose edges are the kernels' data
    dependencies (`xla_gpu_command_buffer_scheduling_mode=CONCURRENT`), independent kernels
    overlap and a step costs about this many kernel latencies, not the kernel count. Edges are
    operand references inside the body; a nested loop, branch or call counts as a chain of its
    own kernel count (`kernels`), bookkeeping instructions as zero."""
    computations = parse_computations(text)
    body = _largest_loop_body(computations, trip_count)
    if not body:
        return 0, []
    instructions = computations[body[0]]
    defined = {inst for inst, _, _ in instructions}
    depth: dict[str, int] = {}
    previous: dict[str, str | None] = {}
    source: dict[str, str] = {}
    memo: dict = {}
    for inst, opcode, rest in instructions:  # HLO text lists operands before their users
        weight = _instruction_cost(computations, inst, opcode, rest, memo, cost)
        # Operands and control predecessors: every name of this computation on the line
        # (attributes name computations, which are not instructions here).
        operands = [name for name in _OPERAND.findall(rest) if name in defined and name != inst]
        best = max(operands, key=lambda name: depth.get(name, 0), default=None)
        depth[inst] = weight + (depth[best] if best in depth else 0)
        previous[inst] = best
        found = re.search(r'op_name="([^"]*)"', rest)
        if weight:
            source[inst] = found.group(1) if found else opcode
    end = max(depth, key=depth.get)
    chain = []
    node: str | None = end
    while node is not None:
        if node in source:
            chain.append((node, source[node]))
        node = previous.get(node)
    return depth[end], chain[::-1]


def trace_name(inst: str, opcode: str, rest: str) -> str:
    """The name a profiler trace gives the kernel of an instruction: a Pallas call's kernel name
    (the op_name's part before `/pallas_call`), else the instruction's name with `_` for `.`
    (XLA names a fusion's kernel so)."""
    if opcode == "custom-call":
        found = re.search(r'op_name="[^"]*?([A-Za-z0-9_]+)/pallas_call"', rest)
        if found:
            return found.group(1)
    return inst.replace(".", "_")


_DEDUPLICATED = re.compile(r'deduplicated_name="([^"]+)"')


def profile_cost(by_name: dict[str, tuple[float, float]], text: str | None = None):
    """A `cost` for `critical_path` from a profile's kernels (`{trace name: (launches per step,
    us per step)}`, `_profile.summarize`'s `by_name`): each kernel's mean us per launch.

    XLA compiles identical fusions once (their `deduplicated_name` is one instruction's) and
    the trace names their launches after one of them, so with the module's `text` an
    instruction also takes the time found under any name of its group. A copy the trace names
    only as a memcpy costs the memcpys' mean; a kernel the trace lacks the median kernel's."""
    per_launch = {name: us / count for name, (count, us) in by_name.items() if count > 0}
    if not per_launch:
        raise ValueError("profile_cost: the profile has no kernels")
    copies = [us for name, us in per_launch.items() if "memcpy" in name.lower()]
    ordered = sorted(per_launch.values())
    median = ordered[len(ordered) // 2]
    copy_us = sum(copies) / len(copies) if copies else median
    groups: dict[str, list[str]] = {}
    if text is not None:
        for body in parse_computations(text).values():
            for inst, _, rest in body:
                found = _DEDUPLICATED.search(rest)
                if found:
                    groups.setdefault(found.group(1), []).append(inst)

    def cost(inst: str, opcode: str, rest: str) -> float:
        found = _DEDUPLICATED.search(rest)
        names = [trace_name(inst, opcode, rest)]
        names += [m.replace(".", "_") for m in groups.get(found.group(1), [])] if found else []
        for name in names:
            if name in per_launch:
                return per_launch[name]
        return copy_us if opcode == "copy" else median

    return cost


def loop_listing(text: str, trip_count: int) -> list[tuple[str, str, str]]:
    """(opcode and fusion kind, instruction name, op_name) of every kernel of one iteration of
    the largest loop with known trip count `trip_count` (its body), in schedule order, nested
    loops listed once and every branch of a conditional listed, so each kernel can be traced
    back to the code that made it."""
    computations = parse_computations(text)
    best = _largest_loop_body(computations, trip_count)
    out: list[tuple[str, str, str]] = []

    def walk(name: str) -> None:
        for inst, opcode, rest in computations[name]:
            if opcode in ("while", "conditional", "call"):
                for attribute in ("body", "branch_computations", "true_computation", "false_computation", "to_apply"):
                    for called in _called(rest, attribute):
                        walk(called)
                continue
            if opcode in _FREE:
                continue
            kind = re.search(r"kind=(k\w+)", rest)
            source = re.search(r'op_name="([^"]*)"', rest)
            out.append((opcode + (":" + kind.group(1) if kind else ""), inst, source.group(1) if source else ""))

    for body in best:
        walk(body)
    return out


_TABLE_ROW = re.compile(r"^(\d+) (.*)$")


def stack_frames(text: str) -> dict[int, str]:
    """{stack_frame_id: "file:line function"} from the module's source tables (JAX writes
    FileNames, FunctionNames, FileLocations and StackFrames after the computations), naming
    each frame's own location: the line of Python that made the instruction. Empty where the
    text has no tables."""
    tables: dict[str, dict[int, str]] = {}
    current = None
    for line in text.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            current = tables.setdefault(line, {})
            continue
        match = _TABLE_ROW.match(line) if current is not None else None
        if match:
            current[int(match.group(1))] = match.group(2)
        elif current is not None and line.strip():
            current = None
    files, functions = tables.get("FileNames", {}), tables.get("FunctionNames", {})
    locations = {}
    for i, row in tables.get("FileLocations", {}).items():
        fields = dict(re.findall(r"(\w+)=(\d+)", row))
        path = files.get(int(fields.get("file_name_id", 0)), '"?"').strip('"')
        function = functions.get(int(fields.get("function_name_id", 0)), '"?"').strip('"')
        short = "/".join(path.split("/")[-2:])
        locations[i] = f"{short}:{fields.get('line', '?')} {function}"
    frames = {}
    for i, row in tables.get("StackFrames", {}).items():
        loc = re.search(r"file_location_id=(\d+)", row)
        if loc:
            frames[i] = locations.get(int(loc.group(1)), "?")
    return frames


def loop_sources(text: str, trip_count: int) -> list[str]:
    """The source line ("file:line function", :func:`stack_frames`) of each kernel of
    :func:`loop_listing`, in the same order ("" where the instruction names no frame)."""
    frames = stack_frames(text)
    computations = parse_computations(text)
    rests = {inst: rest for body in computations.values() for inst, _, rest in body}
    out = []
    for _, inst, _ in loop_listing(text, trip_count):
        frame = re.search(r"stack_frame_id=(\d+)", rests.get(inst, ""))
        out.append(frames.get(int(frame.group(1)), "") if frame else "")
    return out


def main(argv=None) -> None:
    """`python benchmarks/_hlo.py FILE[.gz] --trip N [--critical-path]`: the kernels of one loop
    iteration, or the longest chain of dependent ones."""
    import argparse
    import collections
    import gzip

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("file")
    parser.add_argument("--trip", type=int, required=True, help="the loop's trip count (e.g. the episode length)")
    parser.add_argument("--critical-path", action="store_true",
                        help="list the longest chain of dependent kernels instead of every kernel")
    parser.add_argument("--sources", action="store_true",
                        help="name each kernel's line of Python (the module's stack frames) and count by line")
    args = parser.parse_args(argv)
    opener = gzip.open if args.file.endswith(".gz") else open
    with opener(args.file, "rt", encoding="utf-8") as f:
        text = f.read()
    if args.critical_path:
        length, chain = critical_path(text, args.trip)
        for inst, source in chain:
            print(f"{inst[:36]:36s} {source[:140]}")
        print(f"\n{length} kernels on the longest dependent chain of one iteration "
              f"(of {loop_kernels(text, args.trip)} kernels)")
        return
    listing = loop_listing(text, args.trip)
    if args.sources:
        lines = loop_sources(text, args.trip)
        for (kind, inst, _), line in zip(listing, lines, strict=True):
            print(f"{kind:22s} {inst[:36]:36s} {line or '(no frame)'}")
        print(f"\n{len(listing)} kernels per iteration; by line of Python:")
        for name, count in collections.Counter(line or "(no frame)" for line in lines).most_common():
            print(f"{count:5d}  {name}")
        return
    groups = collections.Counter()
    for kind, inst, source in listing:
        print(f"{kind:22s} {inst[:36]:36s} {source[:140]}")
        parts = [p for p in source.split("/") if p and not p.startswith(("jit(", "vmap(", "while", "body", "closed_call",
                                                                         "eval_jaxpr"))]
        groups[" / ".join(parts[:2]) or "(no op_name)"] += 1
    print(f"\n{len(listing)} kernels per iteration; by op_name:")
    for name, count in groups.most_common():
        print(f"{count:5d}  {name}")


if __name__ == "__main__":
    main()
