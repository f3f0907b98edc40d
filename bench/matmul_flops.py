"""Attainable matmul FLOP/s on this machine, JAX (XLA:CPU) and PyTorch, fp32 and bf16.

    python bench/matmul_flops.py [--repeats 5] [--out bench/results/matmul_flops.json]

The ceiling the forecaster's achieved FLOP/s is compared with (bench/forecaster.py calls
`jax_rates` / `torch_rates` inside its own workers, so each side's ceiling is measured at
that worker's thread setting). Shapes: square 512 / 1024 / 2048 and the forecaster's own
GEMMs at batch 64 (the interaction qkv projection over 64 x 16 frames x 9 agents, the
interaction FFN, the decoder's per-step LSTM recurrence over 64 x 9 mode rows). bf16 means
bf16 inputs with float32 accumulation (JAX: preferred_element_type=f32, as the model's
`layers.mm`; torch: a bf16 matmul, which MKL-DNN accumulates in f32). FLOPs = 2 m k n; the
rate is that of the fastest of `--repeats` timed calls after a warm-up, each call waited
for (an attainable ceiling: on this shared 2-vCPU VM a median mixes in other tenants).
Here torch runs in subprocesses with OMP_WAIT_POLICY=PASSIVE at 2 and 1 threads
(docs/design.md 9.2); JAX in this process at the default (every core) and in a subprocess pinned
to one core.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, print_rows, python_cmd, result  # noqa: E402

from cotdrive_jax.io_utils import write_json  # noqa: E402

# (name, m, k, n): square ceilings, then the model's GEMMs at training batch 64.
SHAPES = (("square 512", 512, 512, 512), ("square 1024", 1024, 1024, 1024),
          ("square 2048", 2048, 2048, 2048),
          ("model qkv 9216x64x192", 9216, 64, 192), ("model ffn 9216x64x128", 9216, 64, 128),
          ("model lstm step 576x64x256", 576, 64, 256))
DTYPES = ("float32", "bfloat16")


def _best_rate(fn, flops: float, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return flops / min(times)


def jax_rates(repeats: int = 5, shapes=SHAPES) -> dict[str, dict[str, float]]:
    """{dtype: {shape name: FLOP/s}} for jitted jnp.dot."""
    # why: JAX loads only where it runs (the torch side's process never imports it)
    import jax
    import jax.numpy as jnp

    dot = jax.jit(lambda a, b: jnp.dot(a, b, preferred_element_type=jnp.float32))
    out: dict[str, dict[str, float]] = {}
    for dtype in DTYPES:
        dt = jnp.dtype(dtype)
        rates = {}
        for name, m, k, n in shapes:
            a = jnp.asarray(np.random.default_rng(0).standard_normal((m, k)), dt)
            b = jnp.asarray(np.random.default_rng(1).standard_normal((k, n)), dt)
            rates[name] = _best_rate(lambda a=a, b=b: jax.block_until_ready(dot(a, b)),
                                       2.0 * m * k * n, repeats)
        out[dtype] = rates
    return out


def torch_rates(repeats: int = 5, shapes=SHAPES) -> dict[str, dict[str, float]]:
    """{dtype: {shape name: FLOP/s}} for torch.matmul at the current thread setting."""
    # why: torch loads only in the torch side's process (never beside JAX)
    import torch

    out: dict[str, dict[str, float]] = {}
    with torch.inference_mode():
        for dtype in DTYPES:
            dt = getattr(torch, dtype)
            rates = {}
            for name, m, k, n in shapes:
                a = torch.randn(m, k).to(dt)
                b = torch.randn(k, n).to(dt)
                rates[name] = _best_rate(lambda a=a, b=b: torch.matmul(a, b),
                                           2.0 * m * k * n, repeats)
            out[dtype] = rates
    return out


def best(rates: dict[str, float]) -> float:
    """The attainable ceiling: the best rate over the square shapes."""
    return max(v for k, v in rates.items() if k.startswith("square"))


def _worker(kind: str, repeats: int, out: Path) -> None:
    if kind == "torch":
        # why: torch loads only in the torch side's process (never beside JAX)
        import torch

        torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
        rates = torch_rates(repeats)
    else:
        rates = jax_rates(repeats)
    out.write_text(json.dumps(rates))


def run_worker(kind: str, threads: int, repeats: int, work: Path) -> dict:
    """Rates measured in a fresh subprocess: torch with OMP_WAIT_POLICY=PASSIVE at
    `threads`; JAX pinned to `threads` cores (sched_setaffinity before jax starts)."""
    out = work / f"{kind}{threads}.json"
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": str(threads),
           "MKL_NUM_THREADS": str(threads)}
    cmd = python_cmd(__file__, ["--worker", kind, str(out), "--repeats", str(repeats)],
                     cores=threads if kind == "jax" else None)
    subprocess.run(cmd, check=True, env=env)
    return json.loads(out.read_text())


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "matmul_flops.json")
    p.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return _worker(args.worker[0], args.repeats, Path(args.worker[1]))

    measured = {}
    with tempfile.TemporaryDirectory() as tmp:
        measured["jax, all cores"] = jax_rates(args.repeats)
        measured["jax, 1 core"] = run_worker("jax", 1, args.repeats, Path(tmp))
        for threads in (2, 1):
            measured[f"torch, {threads} threads, OMP_WAIT_POLICY=PASSIVE"] = run_worker(
                "torch", threads, args.repeats, Path(tmp))
    rows = []
    for setting, by_dtype in measured.items():
        for dtype, rates in by_dtype.items():
            for shape, rate in rates.items():
                rows.append((f"{setting}: {dtype} matmul {shape}", rate / 1e9, "GFLOP/s", None))
    out = result(rows, rates=measured,
                 notes=["FLOPs = 2mkn; bf16 = bf16 inputs, f32 accumulation; fastest of "
                        f"{args.repeats} calls after a warm-up"])
    write_json(args.out, out)
    print_rows(rows)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
