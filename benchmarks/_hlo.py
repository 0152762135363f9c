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
    total = 0
    for _, opcode, rest in computations[name]:
        if opcode == "while":
            trip = _TRIP.search(rest)
            n = int(trip.group(1)) if trip else 1
            body = _called(rest, "body")
            cond = _called(rest, "condition")
            total += n * sum(kernels(computations, c, memo) for c in body + cond)
        elif opcode == "conditional":
            branches = _called(rest, "branch_computations") or (
                _called(rest, "true_computation") + _called(rest, "false_computation"))
            total += 1 + max((kernels(computations, c, memo) for c in branches), default=0)
        elif opcode == "call":
            total += sum(kernels(computations, c, memo) for c in _called(rest, "to_apply"))
        elif opcode not in _FREE:
            total += 1
    memo[name] = total
    return total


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


def loop_listing(text: str, trip_count: int) -> list[tuple[str, str, str]]:
    """(opcode and fusion kind, instruction name, op_name) of every kernel of one iteration of
    the largest loop with known trip count `trip_count` (its body), in schedule order, nested
    loops listed once and every branch of a conditional listed, so each kernel can be traced
    back to the code that made it."""
    computations = parse_computations(text)
    best, best_count = None, -1
    for instructions in computations.values():
        for _, opcode, rest in instructions:
            trip = _TRIP.search(rest) if opcode == "while" else None
            if trip and int(trip.group(1)) == trip_count:
                count = sum(kernels(computations, c, {}) for c in _called(rest, "body"))
                if count > best_count:
                    best, best_count = _called(rest, "body"), count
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

    for body in best or []:
        walk(body)
    return out


def main(argv=None) -> None:
    """`python benchmarks/_hlo.py FILE[.gz] --trip N`: the kernels of one loop iteration."""
    import argparse
    import collections
    import gzip

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("file")
    parser.add_argument("--trip", type=int, required=True, help="the loop's trip count (e.g. the episode length)")
    args = parser.parse_args(argv)
    opener = gzip.open if args.file.endswith(".gz") else open
    with opener(args.file, "rt", encoding="utf-8") as f:
        listing = loop_listing(f.read(), args.trip)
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
