"""What a compiled XLA program does, read from its optimised HLO text and a profiler trace.

- `dot_flops(hlo)`: matmul FLOPs of one run, 2 * prod(output dims) * prod(contracted dims)
  summed over every dot (also those inside fusions), each multiplied by how many times its
  computation runs: a while body by its known trip count (lax.scan), nested loops by the
  product. XLA's own `cost_analysis()["flops"]` counts each while body once, so for this
  model (LSTM scans of 4-25 steps) it undercounts.
- `op_kinds(hlo)`: instruction name -> "matmul" (a dot, a convolution, or a fusion holding
  one, e.g. XLA:CPU's YNNPACK dot fusions), "while" (a loop: its body's ops are traced
  on their own), or the opcode ("fusion", "copy", ...).
- `trace_breakdown(trace_dir, kinds, runs)`: milliseconds per run in each kind, from the
  `*.trace.json.gz` that `jax.profiler.trace` writes (XLA:CPU traces every thunk);
  `matmul_ms(untraced_ms, profile)` applies its matmul share to an untraced time.
"""

from __future__ import annotations

import collections
import gzip
import json
import math
import re
from pathlib import Path

_SHAPE = re.compile(r"([a-z]\w*)\[([\d,]*)\]")
_INSTR = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = (.+?) ([a-z][\w\-]*)\((.*)$")
_HEADER = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) \((.*)\) -> .* \{$")
_PARAM = re.compile(r"([\w.\-]+): ([a-z]\w*\[[\d,]*\])")
_CALLEE = re.compile(r"\b(calls|body|to_apply|condition)=%?([\w.\-]+)")
_TRIP = re.compile(r'"known_trip_count":\{"n":"(\d+)"\}')


def _dims(shape: str) -> list[int]:
    m = _SHAPE.search(shape)
    return [int(d) for d in m.group(2).split(",") if d] if m else []


def _dimlist(text: str, key: str) -> list[int]:
    m = re.search(key + r"=\{([\d,]*)\}", text)
    return [int(d) for d in m.group(1).split(",") if d] if m else []


def parse(hlo: str) -> tuple[dict, list[str]]:
    """{computation: {"shapes": {name: shape}, "instrs": [(name, op, shape, rest)]}} and
    the computations in text order (callees before callers; ENTRY last)."""
    comps: dict[str, dict] = {}
    order: list[str] = []
    cur = None
    for line in hlo.splitlines():
        h = _HEADER.match(line)
        if h:
            cur = h.group(1)
            comps[cur] = {"shapes": dict(_PARAM.findall(h.group(2))), "instrs": [],
                          "entry": line.startswith("ENTRY")}
            order.append(cur)
            continue
        m = _INSTR.match(line) if cur else None
        if m:
            name, shape, op, rest = m.groups()
            comps[cur]["shapes"][name] = shape
            comps[cur]["instrs"].append((name, op, shape, rest))
    return comps, order


def multiplicity(comps: dict, order: list[str]) -> dict[str, int]:
    """How many times each computation runs per program run (while bodies x trip count)."""
    mult = collections.Counter({c: 1 for c in order if comps[c]["entry"]})
    for c in reversed(order):  # callers come after their callees in HLO text
        for _, op, _, rest in comps[c]["instrs"]:
            trip = _TRIP.search(rest)
            for kind, callee in _CALLEE.findall(rest):
                # A loop body runs trip-count times; with no known trip count it is counted
                # once, as XLA's cost analysis does.
                n = int(trip.group(1)) if (op == "while" and kind == "body" and trip) else 1
                mult[callee] += mult[c] * n
    return mult


def _dot_flops(comp: dict, shape: str, rest: str) -> float:
    operands = re.findall(r"%([\w.\-]+)", rest.split(")", 1)[0])
    lhs = _dims(comp["shapes"].get(operands[0], "")) if operands else []
    contract = _dimlist(rest, "lhs_contracting_dims")
    k = math.prod(lhs[i] for i in contract) if lhs else 0
    return 2.0 * math.prod(_dims(shape)) * k


def dot_flops(hlo: str) -> float:
    comps, order = parse(hlo)
    mult = multiplicity(comps, order)
    total = 0.0
    for c, comp in comps.items():
        for _, op, shape, rest in comp["instrs"]:
            if op == "dot":
                total += mult[c] * _dot_flops(comp, shape, rest)
    return total


def op_kinds(hlo: str) -> dict[str, str]:
    comps, _ = parse(hlo)
    has_dot = {c: any(op in ("dot", "convolution") for _, op, _, _ in comp["instrs"])
               for c, comp in comps.items()}
    kinds = {}
    for comp in comps.values():
        for name, op, _, rest in comp["instrs"]:
            callee = re.search(r"\bcalls=%?([\w.\-]+)", rest)
            if op in ("dot", "convolution") or (op == "fusion" and callee
                                                 and has_dot.get(callee.group(1))):
                kinds[name] = "matmul"
            else:
                kinds[name] = op
    return kinds


def trace_breakdown(trace_dir: str | Path, kinds: dict[str, str], runs: int) -> dict[str, float]:
    """Wall ms per run during which ops of each kind ran, from the newest trace under
    trace_dir: the union of the op events' intervals over every thread (XLA:CPU runs
    independent ops side by side on a multi-core pool, so summed durations would exceed
    the wall time), plus "all" (any op). "while" is left out: its body's ops are events
    of their own."""
    files = sorted(Path(trace_dir).rglob("*.trace.json.gz"))
    if not files:
        raise FileNotFoundError(f"no *.trace.json.gz under {trace_dir}")
    events = json.load(gzip.open(files[-1]))["traceEvents"]
    spans: dict[str, list] = collections.defaultdict(list)
    for e in events:
        kind = kinds.get(e.get("name")) if e.get("ph") == "X" else None
        if kind and kind != "while":
            span = (float(e["ts"]), float(e["ts"]) + float(e["dur"]))
            spans[kind].append(span)
            spans["all"].append(span)
    return {kind: _union_us(s) / 1e3 / runs for kind, s in spans.items()}


def _union_us(spans: list) -> float:
    total, end = 0.0, -math.inf
    for a, b in sorted(spans):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def matmul_ms(untraced_ms: float, profile: dict[str, float]) -> float:
    """The untraced run's ms in matmuls: the profiler slows a run a little (more so on
    several threads), so its matmul share, not its milliseconds, is what carries over."""
    return untraced_ms * profile["matmul"] / profile["all"]
