"""The forecaster bench's JAX side: train.py's step on one device, timed and profiled.

`jax_train_setup` and `time_train_steps` serve bench/forecaster.py's JAX worker
(`jax_worker`, `jax_dtype`: samples/s, inference latency, compile times, peak RSS, HLO
matmul FLOPs, the profiled time split) and the GPU bench (bench/device). Imported only in
JAX processes: the torch worker never loads it.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import hlo_stats
import jax
import ml_collections
import numpy as np
from common import peak_rss_mib, reset_peak_rss, rss_mib
from flax import nnx
from forecaster_job import PROFILE_STEPS, TRAIN_BATCH, read_job, timed
from matmul_flops import jax_rates

from cotdrive_jax import host_memory, sharding, train


def flat_params(params) -> dict[str, np.ndarray]:
    """nnx.State -> {"a/b/c": float32 array}, the flat form export.convert reads."""
    out = {}

    def walk(node, prefix):
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{prefix}/{k}" if prefix else str(k))
        else:
            out[prefix] = np.asarray(node, np.float32)

    walk(params.to_pure_dict(), "")
    return out


def jax_worker(work: Path, out: Path) -> None:
    malloc_reuse = host_memory.keep_freed_memory()  # as train.main does, before any step
    job, cfg, batches = read_job(work)
    res = {"cores": len(os.sched_getaffinity(0)), "jax": jax.__version__,
           "malloc_reuse": malloc_reuse, "dtypes": {}}
    for dtype in job["dtypes"]:
        cfg.dtype = dtype
        res["dtypes"][dtype] = jax_dtype(cfg, job, batches, work)
    res["matmul"] = jax_rates(repeats=5)
    out.write_text(json.dumps(res))


def jax_train_setup(cfg, job: dict, batches: dict):
    """(graphdef, params, state, jitted train step, train batches, mesh) of a bench job on
    one device: the train step of train.py with the job's optimiser settings."""
    t = job["train"]
    tcfg = ml_collections.ConfigDict({k: t[k] for k in ("lr", "lr_min", "restart_epochs",
                                                        "clip_norm", "b1", "b2")})
    mesh = sharding.data_mesh(jax.devices()[:1])
    graphdef, params, rest = train.split_model(train.build_model(cfg, 0))
    tx, _ = train.make_optimizer(tcfg, t["steps_per_epoch"])
    state = jax.device_put(train.init_state(params, rest, tx), sharding.replicated(mesh))
    step = train.jit_train_step(train.make_train_step(graphdef, tx, alpha=t["alpha"],
                                                      num_lon=cfg.num_lon), mesh)
    tb = [sharding.shard_batch(b, mesh) for b in batches["train"]]
    return graphdef, params, state, step, tb, mesh


def time_train_steps(step, state, batches: list, rng, repeats: int):
    """(state, first loss, seconds, times): one step for its loss, a warm-up pass, then
    `repeats` timed passes over `batches` (`timed`), each step waited for (docs/design.md 9.3:
    as train.py does)."""
    state, m = step(state, batches[0], rng)
    first_loss = float(m["loss"])
    for b in batches[1:]:  # warm-up pass
        state, m = step(state, b, rng)
        jax.block_until_ready(m)

    def run_train():
        nonlocal state
        for b in batches:
            state, m = step(state, b, rng)
            jax.block_until_ready(m)

    seconds, times = timed(run_train, repeats)
    return state, first_loss, seconds, times


def compile_forward(graphdef, state, infer_batches: list, mesh):
    """(the jitted forward, its compiled program, params, rest, the inference batches on
    the mesh, compile seconds): the inference half of the JAX bench and the device bench."""

    @jax.jit
    def forward(p, r, batch):
        return nnx.merge(graphdef, p, r)(batch)

    ib = [sharding.shard_batch(b, mesh) for b in infer_batches]
    p, r = state["params"], state["rest"]
    c0 = time.perf_counter()
    fcomp = forward.lower(p, r, ib[0]).compile()
    return forward, fcomp, p, r, ib, time.perf_counter() - c0


def jax_dtype(cfg, job, batches, work: Path) -> dict:
    """The JAX measurements at one compute dtype (see bench/forecaster.py's docstring)."""
    rss0 = rss_mib()
    reset_peak_rss()
    graphdef, params, state, step, tb, mesh = jax_train_setup(cfg, job, batches)
    if not (work / "params.npz").exists():  # the torch workers' weights
        np.savez(work / "params.npz", **flat_params(params))
    rng = jax.random.key(0)
    c0 = time.perf_counter()
    compiled = step.lower(state, tb[0], rng).compile()
    train_compile = time.perf_counter() - c0
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    mem = compiled.memory_analysis()
    state, first_loss, train_s, train_times = time_train_steps(step, state, tb, rng,
                                                               job["repeats"])
    train_peak = peak_rss_mib() - rss0

    forward, fcomp, p, r, ib, infer_compile = compile_forward(graphdef, state,
                                                              batches["infer"], mesh)
    fcost = fcomp.cost_analysis()
    fcost = fcost[0] if isinstance(fcost, list) else fcost
    jax.block_until_ready(forward(p, r, ib[0]))

    def run_infer():
        for b in ib:
            o = forward(p, r, b)
        jax.block_until_ready(o)

    infer_s, infer_times = timed(run_infer, job["repeats"])
    train_hlo, infer_hlo = compiled.as_text(), fcomp.as_text()
    with tempfile.TemporaryDirectory(prefix="jax_trace_") as trace:
        with jax.profiler.trace(trace):
            for b in tb[:PROFILE_STEPS]:
                state, m = compiled(state, b, rng)
                jax.block_until_ready(m)
        train_profile = hlo_stats.trace_breakdown(trace, hlo_stats.op_kinds(train_hlo),
                                                  PROFILE_STEPS)
    with tempfile.TemporaryDirectory(prefix="jax_trace_") as trace:
        with jax.profiler.trace(trace):
            for b in ib:  # the state after the traced train steps (the old one is donated)
                jax.block_until_ready(fcomp(state["params"], state["rest"], b))
        infer_profile = hlo_stats.trace_breakdown(trace, hlo_stats.op_kinds(infer_hlo), 1)
    buffers = None
    if mem is not None:
        buffers = (mem.argument_size_in_bytes + mem.output_size_in_bytes
                   + mem.temp_size_in_bytes) / 2**20
    return {"train_samples_s": len(tb) * TRAIN_BATCH / train_s, "train_times": train_times,
            "infer_s": infer_s, "infer_times": infer_times, "first_loss": first_loss,
            "compile_train_s": train_compile, "compile_infer_s": infer_compile,
            "train_flops": hlo_stats.dot_flops(train_hlo),
            "infer_flops_per_batch": hlo_stats.dot_flops(infer_hlo),
            "xla_cost_train_flops": float(cost.get("flops", float("nan"))),
            "xla_cost_infer_flops": float(fcost.get("flops", float("nan"))),
            "train_profile_ms": train_profile, "infer_profile_ms": infer_profile,
            "train_peak_rss_mib": train_peak, "xla_train_buffers_mib": buffers}
