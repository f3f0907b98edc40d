"""The forecaster bench's torch side: the PyTorch twin (cotdrive_jax.export), eager and
torch.compile, timed and profiled from the same weights and batches as the JAX side.

Imported only in the torch worker process (bench/forecaster.py --torch-worker), so JAX
and torch never share a process.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch._dynamo
from common import peak_rss_mib, reset_peak_rss, rss_mib
from forecaster_job import INFER_BATCHES, PROFILE_STEPS, TRAIN_BATCH, read_job, sgdr_lr, timed
from matmul_flops import torch_rates
from torch.profiler import ProfilerActivity, profile

from cotdrive_jax import host_memory
from cotdrive_jax.export import torch_loss
from cotdrive_jax.export.convert import build_torch_model


def torch_worker(work: Path, out: Path, threads: int) -> None:
    malloc_reuse = host_memory.keep_freed_memory()  # the JAX worker's malloc setting too
    torch.set_num_threads(threads)
    job, cfg, batches = read_job(work)
    t = job["train"]
    flat = dict(np.load(work / "params.npz"))
    tensors = {kind: [{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in b.items()}
                      for b in bs] for kind, bs in batches.items()}
    res = {"threads": torch.get_num_threads(), "torch": torch.__version__,
           "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
           "malloc_reuse": malloc_reuse, "dtypes": {}}
    for dtype in job["dtypes"]:
        cfg.dtype = dtype  # the twin autocasts to bf16 itself for dtype=bfloat16
        res["dtypes"][dtype] = {}
        for mode in job["torch_modes"]:
            rss0 = rss_mib()
            reset_peak_rss()
            model = build_torch_model(flat, cfg).train()  # no dropout: train == eval
            params = [q for q in model.parameters() if q.requires_grad]
            opt = torch.optim.Adam(params, lr=t["lr"], betas=(t["b1"], t["b2"]), fused=True)

            def loss_fn(batch, model=model):
                return torch_loss(outputs=model(batch), batch=batch, alpha=t["alpha"],
                                  num_lon=cfg.num_lon)[0]

            fwd = model
            if mode == "compile":
                # allow_rnn: Dynamo traces nn.LSTM instead of breaking the graph at each
                # of the model's 11 LSTMs (one graph, no breaks; its own hint says so).
                torch._dynamo.config.allow_rnn = True
                loss_fn = torch.compile(loss_fn)
                fwd = torch.compile(model)
            count = [0]

            def train_step(batch, loss_fn=loss_fn, opt=opt, params=params, count=count):
                for g in opt.param_groups:
                    g["lr"] = sgdr_lr(count[0], t)
                opt.zero_grad(set_to_none=True)
                loss = loss_fn(batch)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, t["clip_norm"])
                opt.step()
                count[0] += 1
                return loss

            c0 = time.perf_counter()
            first_loss = float(train_step(tensors["train"][0]).detach())
            first_s = time.perf_counter() - c0
            c0 = time.perf_counter()
            train_step(tensors["train"][1 % len(tensors["train"])])
            warm_s = time.perf_counter() - c0
            for b in tensors["train"][2:]:
                train_step(b)

            def run_train(train_step=train_step):
                for b in tensors["train"]:
                    train_step(b)

            train_s, train_times = timed(run_train, job["repeats"])
            train_peak = peak_rss_mib() - rss0
            profile = None
            infer_profile = None
            if mode == "eager":  # compiled graphs run inductor kernels, not these aten ops
                profile = torch_profile(train_step, tensors["train"][:PROFILE_STEPS],
                                        runs=PROFILE_STEPS)
                with torch.no_grad():  # all 10 batches: one inference run
                    infer_profile = torch_profile(fwd, tensors["infer"], runs=1)

            def run_infer(fwd=fwd):
                with torch.no_grad():
                    for b in tensors["infer"]:
                        fwd(b)

            with torch.no_grad():
                c0 = time.perf_counter()
                fwd(tensors["infer"][0])
                infer_first = time.perf_counter() - c0
            run_infer()
            infer_s, infer_times = timed(run_infer, job["repeats"])
            res["dtypes"][dtype][mode] = {
                "train_samples_s": len(tensors["train"]) * TRAIN_BATCH / train_s,
                "train_times": train_times, "infer_s": infer_s, "infer_times": infer_times,
                "first_loss": first_loss, "compile_train_s": first_s - warm_s,
                "compile_infer_s": infer_first - infer_s / INFER_BATCHES,
                "train_peak_rss_mib": train_peak, "train_profile_ms": profile,
                "infer_profile_ms": infer_profile}
    res["matmul"] = torch_rates(repeats=5)
    out.write_text(json.dumps(res))


# aten ops by kind (self CPU time): the GEMM kernels, the fused oneDNN LSTM layers (their
# gate GEMMs with the cell's elementwise work) and the fused SDPA attention kernels.
TORCH_KINDS = {
    "matmul": ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm",
               "aten::mkldnn_convolution", "aten::convolution_backward"),
    "lstm (oneDNN, cell included)": ("aten::mkldnn_rnn_layer",
                                     "aten::mkldnn_rnn_layer_backward"),
    "attention (SDPA kernel)": ("aten::_scaled_dot_product_flash_attention_for_cpu",
                                "aten::_scaled_dot_product_flash_attention_for_cpu_backward"),
}


def torch_profile(fn, batches, *, runs: int) -> dict[str, float]:
    """ms per run (fn over `batches` makes `runs` runs, as hlo_stats.trace_breakdown counts
    them) in each kind of TORCH_KINDS, the rest as "other" (self times of the aten ops;
    Python between them is not counted)."""
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for b in batches:
            fn(b)
    kind_of = {op: kind for kind, ops in TORCH_KINDS.items() for op in ops}
    out: dict[str, float] = {}
    for ev in prof.key_averages():
        kind = kind_of.get(ev.key, "other")
        out[kind] = out.get(kind, 0.0) + ev.self_cpu_time_total / 1e3 / runs
    return out
