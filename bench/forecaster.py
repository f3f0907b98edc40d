"""Forecaster throughput, JAX vs its PyTorch twin (cotdrive_jax.export), same weights and data.

    python bench/forecaster.py [--windows DIR --text DIR] [--ensemble 3x2] [--steps 10]
        [--repeats 3] [--threads 2,1] [--quick] [--out bench/results/forecaster.json]

One run, one set of weights (the JAX model's seed-0 initialisation, converted to the torch
twin's state_dict by `export.convert.torch_state_dict`), one set of batches (written once
to a temp folder and read by every worker). Each side runs in its own subprocess so the
thread settings and memory peaks are its own:
- JAX: pinned to as many cores as torch has threads (XLA sizes its pool from that);
- torch: OMP_WAIT_POLICY=PASSIVE at 2 threads and at 1 thread (docs/design.md 9.2: never only
  the spin-waiting default), `torch.set_num_threads`, eager and `torch.compile` (default
  mode, inductor, with Dynamo's allow_rnn so that nn.LSTM is traced into the one graph
  instead of breaking it 11 times; compile time reported).
For fp32 and bf16 (JAX: bf16 matmuls, f32 params, as model.layers; torch: the twin built
with dtype=bfloat16, i.e. CPU autocast to bf16), each worker measures:
- training samples/s at batch 64: forward, stage-2 loss, backward, global-norm clip 10,
  Adam with the SGDR schedule (train.make_train_step; torch: torch_loss,
  clip_grad_norm_, Adam(fused) and the same lr per step); every step waited for; the
  median of `--repeats` runs of `--steps` steps after warm-up; the first step's loss from
  the shared initial weights (the two sides must agree: a check of the setup);
- inference: seconds for 10 batches of 128 (the paper's measure), forward only (torch:
  no_grad), inputs already in memory; median of `--repeats`;
- peak memory: the growth of the process's peak resident set (Linux VmHWM, reset when
  the phase starts) from before the model is built through compiling and training, in
  MiB (compiler memory included, both sides); JAX also reports XLA's buffer plan of the
  compiled train step (arguments + outputs + temporaries: its steady working set);
- matmul FLOPs per train step and per inference batch: every dot of the compiled XLA
  programs times its loop trip counts (bench/hlo_stats.py; XLA's cost analysis counts a
  scan body once), the useful work of the model, used for both sides (the torch twin
  does somewhat more: its decoder LSTM projects the mode one-hot with the shared input);
  the achieved FLOP/s as a fraction of the worker's own attainable matmul FLOP/s
  (bench/matmul_flops.py: the best square-GEMM rate at that setting and dtype);
- where the train step's time goes: `PROFILE_STEPS` steps under each side's profiler
  (JAX: jax.profiler's trace, every XLA op classed as matmul (dots and the fusions that
  hold one) or other; torch eager: torch.profiler self times of the GEMM ops, the oneDNN
  LSTM layers, the SDPA kernels and the rest), and the Amdahl bound it implies: were
  every non-matmul JAX op free, JAX / eager could not exceed eager's step time over
  JAX's matmul time.
Ratios: JAX / torch eager and JAX / torch.compile at the matching setting (JAX on N
cores vs torch at N threads). Targets: training >= 3x eager and
>= 1.5x compile, inference >= 3x eager.
Inputs: a prepared windows folder and its text dataset (`--windows`, `--text`), else
/tmp/lead/hw if present, else windows cut from a fresh 3-minute SUMO highway run with
random unit-norm text features (the encoder is frozen and its features cached).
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, print_rows, python_cmd  # noqa: E402
from forecaster_job import (  # noqa: E402
    INFER_BATCH,
    INFER_BATCHES,
    TRAIN_BATCH,
    load_arrays,
    write_job,
)
from forecaster_report import summarize  # noqa: E402

from cotdrive_jax.io_utils import write_json  # noqa: E402

# The bench's pieces: forecaster_job.py (batches and settings), forecaster_jax.py and
# forecaster_torch.py (the two workers), forecaster_report.py (rows and ratios).
__all__ = ["INFER_BATCH", "INFER_BATCHES", "TRAIN_BATCH", "main", "run_worker"]


def run_worker(kind: str, threads: int, work: Path) -> dict:
    out = work / f"{kind}{threads}.json"
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    if threads > 0:  # 0 (JAX on XLA's default pool) is not a valid OpenMP/MKL setting
        env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    if kind == "jax":
        cores = None if threads == 0 else threads
        cmd = python_cmd(__file__, ["--jax-worker", str(work), str(out)], cores=cores)
    else:
        cmd = python_cmd(__file__, ["--torch-worker", str(work), str(out), str(threads)])
    t = time.perf_counter()
    subprocess.run(cmd, check=True, env=env)
    res = json.loads(out.read_text())
    res["wall_s"] = time.perf_counter() - t
    return res


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--windows", type=Path, default=None)
    p.add_argument("--text", type=Path, default=None)
    p.add_argument("--sim-minutes", type=float, default=3.0)
    p.add_argument("--ensemble", default="3x2")
    p.add_argument("--dtypes", default="float32,bfloat16")
    p.add_argument("--torch-modes", default="eager,compile")
    p.add_argument("--threads", default="2,1",
                   help="torch thread settings; JAX runs all cores for 2, one core for 1")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true",
                   help="smoke run: fp32, 3 steps, 1 repeat, 2 threads, eager only")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "forecaster.json")
    p.add_argument("--jax-worker", nargs=2, type=Path, help=argparse.SUPPRESS)
    p.add_argument("--torch-worker", nargs=3, help=argparse.SUPPRESS)
    p.add_argument("--resummarize", type=Path, default=None,
                   help="rebuild the rows from this earlier result's raw measurements")
    args = p.parse_args(argv)
    if args.jax_worker:
        from forecaster_jax import jax_worker  # why: a worker loads only its own framework

        return jax_worker(*args.jax_worker)
    if args.torch_worker:
        from forecaster_torch import torch_worker  # why: a worker loads only its own framework

        w, o, n = args.torch_worker
        return torch_worker(Path(w), Path(o), int(n))
    if args.quick:
        args.dtypes, args.steps, args.repeats, args.threads = "float32", 3, 1, "2"
        args.torch_modes = "eager"
    if args.resummarize:  # rows of an earlier run's raw measurements (no new timing)
        prev = json.loads(args.resummarize.read_text())
        raw, source, run_args = prev["raw"], prev["source"], prev["args"]
    else:
        run_args = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
        arrays, task, source = load_arrays(args)
        raw = {}
        with tempfile.TemporaryDirectory(prefix="bench_forecaster_") as tmp:
            work = Path(tmp)
            write_job(arrays, task, args, work)
            for threads in (int(x) for x in args.threads.split(",")):
                # JAX pinned to as many cores as torch has threads (on this 2-vCPU
                # machine "2" is every core; on a bigger one it stays a fair pairing).
                raw[f"threads{threads}"] = {
                    "jax": run_worker("jax", threads, work),
                    "torch": run_worker("torch", threads, work)}
    out = summarize(raw, source, run_args)
    write_json(args.out, out)
    print_rows([(r["name"], r["value"], r["unit"], r["target"]) for r in out["rows"]], width=96)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
