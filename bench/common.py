"""Shared pieces of the benchmarks: machine description, result JSON, the printed table."""

from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def machine() -> dict:
    return {"platform": platform.platform(), "cpus": os.cpu_count(),
            "python": platform.python_version()}


def result(rows, **extra) -> dict:
    """The JSON every benchmark writes: date, machine, rows (name, value, unit, target)."""
    return {"date": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": machine(),
            "rows": [{"name": n, "value": float(v), "unit": u, "target": tg}
                     for n, v, u, tg in rows], **extra}


def print_rows(rows, width: int = 78) -> None:
    print(f"\n{'measure':{width}s} {'value':>12s}  unit          target")
    for name, value, unit, target in rows:
        tg = "" if target is None else f">= {target:g} ({'met' if value >= target else 'MISSED'})"
        print(f"{name:{width}s} {value:12,.2f}  {unit:13s} {tg}")


def median_time(fn, repeats: int) -> float:
    """Median wall seconds of `repeats` calls of `fn` (warm it up first)."""
    import numpy as np

    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))
