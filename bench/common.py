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


# The CPU features that change which kernels and dtypes run (docs/design.md section 9):
# results from CPUs that differ in these are different CPU classes.
CPU_FEATURES = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")


def cpu_description(cpuinfo: str | None = None) -> dict:
    """{"cpu": model name, "cpu_features": the CPU_FEATURES this CPU reports} from
    /proc/cpuinfo (empty where it cannot be read)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return {"cpu": platform.processor() or "?", "cpu_features": []}
    model, flags = "?", set()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and model == "?":
            model = value.strip()
        elif key.strip() == "flags" and not flags:
            flags = set(value.split())
    return {"cpu": model, "cpu_features": [f for f in CPU_FEATURES if f in flags]}


def cpu_class(m: dict) -> str:
    """A result's CPU in words: model and the features that matter, or '?' (results
    written before the CPU was recorded)."""
    if "cpu" not in m:
        return "CPU not recorded"
    feats = set(m.get("cpu_features", []))
    bf16 = ("native bf16" if feats & {"avx512_bf16", "amx_bf16"} else "no native bf16")
    isa = "AVX-512" if "avx512f" in feats else ("AVX2, no AVX-512" if "avx2" in feats
                                                else "no AVX2")
    return f"{m['cpu']} ({isa}, {bf16}{', AMX' if 'amx_tile' in feats else ''})"


def machine() -> dict:
    return {"platform": platform.platform(), "cpus": os.cpu_count(),
            "python": platform.python_version(), **cpu_description()}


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
    # why: common.py stays importable without numpy
    import numpy as np

    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def reset_peak_rss() -> None:
    """Reset this process's peak resident set (Linux: VmHWM := VmRSS), so the next
    `peak_rss_mib` is the peak of the phase that follows; a no-op elsewhere."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass


def rss_mib(field: str = "VmRSS") -> float:
    """Resident memory of this process in MiB (field VmRSS now, VmHWM peak); nan if
    /proc is unavailable."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def peak_rss_mib() -> float:
    return rss_mib("VmHWM")


def python_cmd(script: str | Path, args: list[str], cores: int | None = None) -> list[str]:
    """The command running `script args` in a fresh interpreter; with `cores`, the process
    is pinned to the first `cores` CPUs before anything is imported (XLA sizes its thread
    pool from the affinity mask, so this is how JAX gets "1 thread")."""
    if cores is None:
        return [sys.executable, str(script), *args]
    code = (f"import os, runpy, sys; os.sched_setaffinity(0, set(range({int(cores)}))); "
            f"sys.argv = {[str(script), *args]!r}; "
            f"runpy.run_path({str(script)!r}, run_name='__main__')")
    return [sys.executable, "-c", code]
