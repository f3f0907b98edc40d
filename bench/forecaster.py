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
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import hlo_stats  # noqa: E402
from common import (  # noqa: E402
    ROOT,
    peak_rss_mib,
    print_rows,
    python_cmd,
    reset_peak_rss,
    result,
    rss_mib,
)

TRAIN_BATCH, INFER_BATCH, INFER_BATCHES = 64, 128, 10
PROFILE_STEPS = 3  # train steps traced by each side's profiler for the time breakdown
DT = {"float32": "fp32", "bfloat16": "bf16"}
TARGETS = {"train_eager": 3.0, "train_compile": 1.5, "infer_eager": 3.0}
DEFAULT_DATA = Path("/tmp/lead/hw")
TCFG = {"lr": 1e-3, "lr_min": 1e-5, "restart_epochs": 1.0, "clip_norm": 10.0, "b1": 0.9,
        "b2": 0.999, "steps_per_epoch": 100, "alpha": 0.5}


# ------------------------------------------------------------------------------ data
def load_arrays(args):
    """(train-split arrays with text fields, task, source) from a folder or a simulation."""
    from cotdrive_jax.data import forecast_inputs

    windows, text = args.windows, args.text
    if windows is None and (DEFAULT_DATA / "windows" / "meta.json").exists():
        windows, text = DEFAULT_DATA / "windows", DEFAULT_DATA / "text" / "highway"
    if windows:
        text = str(text) if text else None
        arrays = forecast_inputs.forecast_arrays(windows, text, "train", text_dim=384)
        return arrays, forecast_inputs.task_of(windows), f"{windows} (train split)"
    from cotdrive_jax.data import simulate
    from cotdrive_jax.data.tasks import get_task
    from cotdrive_jax.data.windows import make_windows, split_windows

    task = get_task("highway")
    table = simulate.simulate_highway(args.sim_minutes, seed=0, progress=False)
    win = split_windows(make_windows(table, task, seed=0))["train"]
    arrays = {k: win[k] for k in forecast_inputs.MODEL_FIELDS}
    rng = np.random.default_rng(0)
    feat = rng.standard_normal((len(win["lat"]), 384)).astype(np.float32)
    arrays["text_feat"] = feat / np.linalg.norm(feat, axis=1, keepdims=True)
    arrays["text_valid"] = np.ones(len(feat), bool)
    return arrays, task, f"SUMO highway {args.sim_minutes:g} min, seed 0 (train split)"


def take(arrays, start: int, n: int) -> dict:
    idx = (start + np.arange(n)) % len(arrays["lat"])
    return {k: v[idx] for k, v in arrays.items()}


def write_job(arrays, task, args, work: Path) -> None:
    """The shared inputs every worker reads: model config, batches, the settings."""
    from cotdrive_jax.model import model_config

    cfg = model_config()
    cfg.hist_steps, cfg.fut_steps = task.hist_steps, task.fut_steps
    cfg.num_agents, cfg.text_dim = 1 + task.max_neighbours, arrays["text_feat"].shape[1]
    cfg.ensemble = args.ensemble
    batches = {}
    for i in range(args.steps):
        batches.update({f"train{i}/{k}": v for k, v in take(arrays, i * TRAIN_BATCH,
                                                             TRAIN_BATCH).items()})
    for i in range(INFER_BATCHES):
        batches.update({f"infer{i}/{k}": v for k, v in take(arrays, i * INFER_BATCH,
                                                            INFER_BATCH).items()})
    np.savez(work / "batches.npz", **batches)
    job = {"model": cfg.to_dict(), "train": TCFG, "steps": args.steps,
           "repeats": args.repeats, "dtypes": args.dtypes.split(","),
           "torch_modes": args.torch_modes.split(",")}
    (work / "job.json").write_text(json.dumps(job, default=list))


def read_job(work: Path):
    import ml_collections

    job = json.loads((work / "job.json").read_text())
    cfg = ml_collections.ConfigDict(job["model"])
    for k in ("feature_shift", "feature_scale", "rel_scale", "mslstm_scales", "tcn_dilations"):
        cfg[k] = tuple(cfg[k])
    data = np.load(work / "batches.npz")
    split: dict[str, list[dict]] = {"train": [], "infer": []}
    for kind, n in (("train", job["steps"]), ("infer", INFER_BATCHES)):
        for i in range(n):
            prefix = f"{kind}{i}/"
            split[kind].append({k[len(prefix):]: data[k] for k in data.files
                                if k.startswith(prefix)})
    return job, cfg, split


def sgdr_lr(step: int, t: dict) -> float:
    """train.learning_rate's value at `step` (cosine from lr to lr_min, restarting)."""
    cycle = max(1, int(round(t["restart_epochs"] * t["steps_per_epoch"])))
    frac = (step % cycle) / cycle
    alpha = t["lr_min"] / t["lr"]
    return t["lr"] * ((1 - alpha) * 0.5 * (1 + math.cos(math.pi * frac)) + alpha)


def timed(fn, repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)), times


def matmul_ceiling(rates: dict) -> dict[str, float]:
    from matmul_flops import best

    return {dtype: best(r) for dtype, r in rates.items()}


# ------------------------------------------------------------------------------- JAX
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
    import jax
    from matmul_flops import jax_rates

    job, cfg, batches = read_job(work)
    res = {"cores": len(os.sched_getaffinity(0)), "jax": jax.__version__, "dtypes": {}}
    for dtype in job["dtypes"]:
        cfg.dtype = dtype
        res["dtypes"][dtype] = jax_dtype(cfg, job, batches, work)
    res["matmul"] = jax_rates(repeats=5)
    out.write_text(json.dumps(res))


def jax_train_setup(cfg, job: dict, batches: dict):
    """(graphdef, params, state, jitted train step, train batches, mesh) of a bench job on
    one device: the train step of train.py with the job's optimiser settings."""
    import jax
    import ml_collections

    from cotdrive_jax import sharding, train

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
    import jax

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


def jax_dtype(cfg, job, batches, work: Path) -> dict:
    """The JAX measurements at one compute dtype (see the module docstring)."""
    import jax
    from flax import nnx

    from cotdrive_jax import sharding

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

    @jax.jit
    def forward(p, r, batch):
        return nnx.merge(graphdef, p, r)(batch)

    ib = [sharding.shard_batch(b, mesh) for b in batches["infer"]]
    p, r = state["params"], state["rest"]
    c0 = time.perf_counter()
    fcomp = forward.lower(p, r, ib[0]).compile()
    infer_compile = time.perf_counter() - c0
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


# ----------------------------------------------------------------------------- torch
def torch_worker(work: Path, out: Path, threads: int) -> None:
    import torch
    from matmul_flops import torch_rates

    from cotdrive_jax.export import torch_loss
    from cotdrive_jax.export.convert import build_torch_model

    torch.set_num_threads(threads)
    job, cfg, batches = read_job(work)
    t = job["train"]
    flat = dict(np.load(work / "params.npz"))
    tensors = {kind: [{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in b.items()}
                      for b in bs] for kind, bs in batches.items()}
    res = {"threads": torch.get_num_threads(), "torch": torch.__version__,
           "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"), "dtypes": {}}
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
                import torch._dynamo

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
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for b in batches:
            fn(b)
    kind_of = {op: kind for kind, ops in TORCH_KINDS.items() for op in ops}
    out: dict[str, float] = {}
    for ev in prof.key_averages():
        kind = kind_of.get(ev.key, "other")
        out[kind] = out.get(kind, 0.0) + ev.self_cpu_time_total / 1e3 / runs
    return out


# ------------------------------------------------------------------------------ main
FIRST_LOSS_TOL = 1e-4  # fp32; measured gaps are ~6e-6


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


def compare_rows(jx: dict, tr: dict, label: str, ensemble: str) -> tuple[list, dict]:
    """Rows and ratios of one JAX setting against one torch setting."""
    rows, ratios = [], {}
    jcores = jx["matmul"]
    tmm = tr["matmul"]
    for dtype, j in jx["dtypes"].items():
        tag = f"{ensemble}, {DT[dtype]}, {label}"
        ceil_j, ceil_t = matmul_ceiling(jcores)[dtype], matmul_ceiling(tmm)[dtype]
        step_s = TRAIN_BATCH / j["train_samples_s"]
        rows.append((f"JAX train samples/s, batch {TRAIN_BATCH} ({tag})",
                     j["train_samples_s"], "samples/s", None))
        rows.append((f"JAX inference, {INFER_BATCHES} x {INFER_BATCH} ({tag})", j["infer_s"],
                     "s", None))
        prof = j.get("train_profile_ms") or {}
        jax_mm = None
        if prof.get("matmul"):
            jax_mm = hlo_stats.matmul_ms(step_s * 1e3, prof)
            rows.append((f"JAX train step in matmul kernels, profiled share ({tag})",
                         prof["matmul"] / prof["all"] * 100, "%", None))
            rows.append((f"JAX train step in matmul kernels, that share of its time ({tag})",
                         jax_mm, "ms", None))
        rows.append((f"JAX train matmul FLOP/s as % of its matmul ceiling "
                     f"{ceil_j / 1e9:.0f} GFLOP/s ({tag})",
                     j["train_flops"] / step_s / ceil_j * 100, "%", None))
        for mode, tm in tr["dtypes"].get(dtype, {}).items():
            name = "torch eager" if mode == "eager" else "torch.compile"
            rows.append((f"{name} train samples/s ({tag})", tm["train_samples_s"],
                         "samples/s", None))
            rows.append((f"{name} inference, {INFER_BATCHES} x {INFER_BATCH} ({tag})",
                         tm["infer_s"], "s", None))
            tstep = TRAIN_BATCH / tm["train_samples_s"]
            tprof = tm.get("train_profile_ms") or {}
            for kind, ms in sorted(tprof.items()):
                rows.append((f"{name} train step in {kind}, profiled ({tag})", ms, "ms", None))
            iprof = j.get("infer_profile_ms") or {}
            if iprof.get("matmul") and mode == "eager":
                jinf = hlo_stats.matmul_ms(j["infer_s"] * 1e3, iprof)
                rows.append((f"JAX inference (10 x 128) in matmul kernels, profiled share "
                             f"of its time ({tag})", jinf, "ms", None))
                for kind, ms in sorted((tm.get("infer_profile_ms") or {}).items()):
                    rows.append((f"{name} inference (10 x 128) in {kind}, profiled ({tag})",
                                 ms, "ms", None))
                rows.append((f"bound on torch eager / JAX inference if every non-matmul JAX "
                             f"op took no time ({tag})", tm["infer_s"] * 1e3 / jinf, "x",
                             TARGETS.get("infer_eager")))
            if jax_mm and mode == "eager":
                # Amdahl: were every JAX op but its matmuls free, the step would still take
                # jax_mm; no JAX speed-up of the other ops can pass this ratio.
                rows.append((f"bound on JAX / {name} training if every non-matmul JAX op "
                             f"took no time ({tag})", tstep * 1e3 / jax_mm, "x",
                             TARGETS.get("train_eager")))
            rows.append((f"{name} train matmul FLOP/s as % of its matmul ceiling "
                         f"{ceil_t / 1e9:.0f} GFLOP/s ({tag})",
                         j["train_flops"] / tstep / ceil_t * 100, "%", None))
            rt = j["train_samples_s"] / tm["train_samples_s"]
            ri = tm["infer_s"] / j["infer_s"]
            key = "eager" if mode == "eager" else "compile"
            ratios[f"{dtype}/{label}/train_{key}"] = rt
            ratios[f"{dtype}/{label}/infer_{key}"] = ri
            rows.append((f"ratio JAX / {name}, training ({tag})", rt, "x",
                         TARGETS.get(f"train_{key}")))
            rows.append((f"ratio JAX / {name}, inference ({tag})", ri, "x",
                         TARGETS.get(f"infer_{key}")))
            if mode == "compile":
                rows.append((f"{name} compile, train step / forward ({tag})",
                             tm["compile_train_s"] + tm["compile_infer_s"], "s", None))
            rows.append((f"{name} peak RSS growth, build + compile + train ({tag})",
                         tm["train_peak_rss_mib"], "MiB", None))
        rows.append((f"JAX compile, train step + forward ({tag})",
                     j["compile_train_s"] + j["compile_infer_s"], "s", None))
        rows.append((f"JAX peak RSS growth, build + compile + train ({tag})",
                     j["train_peak_rss_mib"], "MiB", None))
        if j["xla_train_buffers_mib"] is not None:
            rows.append((f"JAX XLA buffers of the train step, args + outputs + temps ({tag})",
                         j["xla_train_buffers_mib"], "MiB", None))
    return rows, ratios


def summarize(raw: dict, source: str, run_args: dict) -> dict:
    """The result JSON (rows, ratios, raw) of the workers' measurements."""
    rows, ratios = [], {}
    for key, sides in raw.items():
        threads = int(key.removeprefix("threads"))
        # label: JAX on its cores vs torch at `threads`
        r, q = compare_rows(sides["jax"], sides["torch"], f"{threads} thr",
                            run_args["ensemble"])
        rows += r
        ratios.update(q)
    first = next(iter(raw.values()))
    for dtype, j in first["jax"]["dtypes"].items():
        gaps = [abs(m["first_loss"] - j["first_loss"])
                for m in first["torch"]["dtypes"].get(dtype, {}).values()]
        if gaps:  # the same function from the same weights: ~1e-6 in fp32
            rows.append((f"first-step loss, max |torch - JAX| from the shared weights "
                         f"({DT[dtype]})", max(gaps) * 1e6, "1e-6", None))
            if dtype == "float32" and max(gaps) > FIRST_LOSS_TOL:
                raise SystemExit(f"the fp32 first-step losses differ by {max(gaps):.2e} "
                                 f"(> {FIRST_LOSS_TOL}): the two sides do not run the same "
                                 f"model or data; no timings are reported")
    f32 = first["jax"]["dtypes"].get("float32")
    if f32:
        # Every dot of the compiled programs times its loop trip counts (bench/hlo_stats);
        # XLA's cost analysis counts each scan body once.
        rows.append(("matmul FLOPs per train step (batch 64), HLO dots x loop trips",
                     f32["train_flops"] / 1e9, "GFLOP", None))
        rows.append(("matmul FLOPs per inference batch (128), HLO dots x loop trips",
                     f32["infer_flops_per_batch"] / 1e9, "GFLOP", None))
    return result(rows, source=source, ratios=ratios, raw=raw, args=run_args,
                  notes=["one run; each side in its own subprocess with the same weights and "
                         "batches; 'N thr' = JAX pinned to N cores vs torch at N threads; "
                         "torch always OMP_WAIT_POLICY=PASSIVE; torch.compile = default mode "
                         "(inductor), Dynamo allow_rnn (one graph); ratios > 1 mean JAX is "
                         "faster; inference ratio = torch seconds / JAX seconds"])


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
        return jax_worker(*args.jax_worker)
    if args.torch_worker:
        w, o, n = args.torch_worker
        return torch_worker(Path(w), Path(o), int(n))
    if args.quick:
        args.dtypes, args.steps, args.repeats, args.threads = "float32", 3, 1, "2"
        args.torch_modes = "eager"
    from cotdrive_jax.io_utils import write_json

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
