"""Compute dtype "auto": bfloat16 where this machine runs it fast, float32 elsewhere.

    resolve_dtype("auto", what="text encoder")   # -> "float32" or "bfloat16", printed once

bf16 halves the bytes of every matmul operand, which pays only where the hardware has bf16
arithmetic: a GPU or TPU, or a CPU with native bf16 (the AVX512_BF16 or AMX-BF16
instructions, `avx512_bf16` / `amx_bf16` in /proc/cpuinfo). On other x86-64 CPUs (AVX2
machines, AVX-512 without BF16: most cloud VMs and laptops) XLA and oneDNN emulate bf16 by
converting to float32 and back, which is slower than float32 itself (the MiniLM encoder:
10.8 texts/s in bf16 vs 17.2 in float32 on a 2-core AMD EPYC with AVX2), and oneDNN has no
bf16 LSTM at all there. So "auto" picks bf16 only where it is native.

Native bf16 is not enough for every component: the forecaster (small matmuls, LSTM
scans, a float32 attention kernel) and its exported PyTorch twin ran slower in bf16 than
in float32 on a CPU with AVX512_BF16 and AMX too (CPU_FLOAT32: measured ratios), and the
BERTScore metric must not change with the CPU, so on a CPU their "auto" is float32; on a
GPU or TPU it stays bf16.

The decision reads flags, never a timing, so it is the same on every run of one machine.
Caps that make a CPU act as an older one count: `XLA_FLAGS=--xla_cpu_max_isa=AVX2` (XLA)
and `ONEDNN_MAX_CPU_ISA=AVX2` (oneDNN, PyTorch's CPU kernels) below the bf16 level mean no
native bf16. `COTDRIVE_CPU_FLAGS="flag flag ..."` replaces /proc/cpuinfo's flags (tests
fake both branches with it; a user can force the decision without editing configs).
Explicit "float32" / "bfloat16" are returned unchanged everywhere.
"""

from __future__ import annotations

import functools
import logging
import os
import re
import sys
from pathlib import Path

log = logging.getLogger(__name__)

CHOICES = ("auto", "float32", "bfloat16")

# Components ("what") whose "auto" is float32 on every CPU, native bf16 included, and why:
# the forecaster and its export measured slower in bf16 (bench/forecaster.py, 2-core Xeon
# with AVX512_BF16 + AMX, 2026-12-18, bf16 / float32 speed at 2 / 1 threads); BERTScore is
# a metric, whose value must not depend on the CPU class (in bf16 identical texts scored
# 0.9994 there, not 1).
CPU_FLOAT32 = {
    "BERTScore model": "a metric must give the same score on every CPU (bf16 moved it by "
                       "~6e-4 on a CPU with native bf16)",
    "forecaster": "its bf16 runs slower than float32 on a CPU even with native bf16 "
                  "(measured: training 0.84x / 0.79x, inference 0.68x / 0.81x at 2 / 1 threads)",
    "export": "the PyTorch twin's bf16 runs slower than its float32 on a CPU even with "
              "native bf16 (measured: training 0.82x / 0.91x, inference 0.79x / 0.85x at 2 / 1 "
              "threads)",
}
# /proc/cpuinfo flags of CPUs with bf16 arithmetic (Cooper Lake / Zen 4 and later, AMX).
NATIVE_BF16_FLAGS = ("avx512_bf16", "amx_bf16")
FLAGS_ENV = "COTDRIVE_CPU_FLAGS"
# ISA caps at or above which bf16 stays native (XLA's --xla_cpu_max_isa and oneDNN's
# ONEDNN_MAX_CPU_ISA names; oneDNN spells AMX "avx512_core_amx").
_NATIVE_CAPS = re.compile(r"^(avx512_?bf16|avx512_core_bf16|amx.*|avx512_core_amx.*|all)$",
                          re.IGNORECASE)


def cpu_flags(cpuinfo: str | os.PathLike = "/proc/cpuinfo") -> frozenset[str]:
    """The CPU's feature flags ($COTDRIVE_CPU_FLAGS if set; empty where unreadable)."""
    if FLAGS_ENV in os.environ:
        return frozenset(os.environ[FLAGS_ENV].lower().split())
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() in ("flags", "Features"):
            return frozenset(value.lower().split())
    return frozenset()


def _isa_cap() -> str | None:
    """The ISA cap in force (XLA's, then oneDNN's), or None."""
    m = re.search(r"--xla_cpu_max_isa=(\S+)", os.environ.get("XLA_FLAGS", ""))
    if m:
        return f"XLA_FLAGS --xla_cpu_max_isa={m.group(1)}"
    if os.environ.get("ONEDNN_MAX_CPU_ISA"):
        return f"ONEDNN_MAX_CPU_ISA={os.environ['ONEDNN_MAX_CPU_ISA']}"
    return None


def native_bf16(*, backend: str | None = None,
                flags: frozenset[str] | None = None) -> tuple[bool, str]:
    """(does this machine run bf16 natively, why) for JAX `backend` (default: JAX's)."""
    if backend is None:
        backend = _jax_backend()
    if backend in ("gpu", "cuda", "rocm", "tpu"):
        return True, f"the {backend.upper()} backend runs bf16 natively"
    flags = cpu_flags() if flags is None else flags
    have = [f for f in NATIVE_BF16_FLAGS if f in flags]
    if not have:
        return False, (f"this CPU has no native bf16 (no {' / '.join(NATIVE_BF16_FLAGS)} "
                       "flag; bf16 would be emulated, slower than float32)")
    cap = _isa_cap()
    if cap and not _NATIVE_CAPS.match(cap.rsplit("=", 1)[1]):
        return False, f"{cap} caps the CPU below its native bf16 ({have[0]})"
    return True, f"this CPU has native bf16 ({have[0]})"


def _jax_backend() -> str:
    try:
        # deferred: the torch-only export side resolves dtypes without jax installed
        import jax
    except ImportError:  # the torch-only export side: only the CPU is considered
        return "cpu"
    return jax.default_backend()


def resolve_dtype(dtype: str, *, what: str, backend: str | None = None,
                  flags: frozenset[str] | None = None, announce: bool = True) -> str:
    """`dtype` as "float32" or "bfloat16"; "auto" decided by native_bf16 and announced in
    one line on stderr, once per (what, choice) in a process."""
    if dtype not in CHOICES:
        raise ValueError(f"{what}: dtype {dtype!r}: choose one of {CHOICES}")
    if dtype != "auto":
        return dtype
    backend = _jax_backend() if backend is None else backend
    native, why = native_bf16(backend=backend, flags=flags)
    if native and backend == "cpu" and what in CPU_FLOAT32:
        native, why = False, f"{why}, but {CPU_FLOAT32[what]}"
    chosen = "bfloat16" if native else "float32"
    if announce:
        _announce(what, chosen, why)
    return chosen


@functools.cache
def _announce(what: str, chosen: str, why: str) -> None:
    line = f"{what}: dtype auto -> {chosen}: {why}"
    log.info(line)
    if not logging.getLogger().hasHandlers():  # a plain script or notebook: still say it
        print(line, file=sys.stderr)
