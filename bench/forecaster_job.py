"""The forecaster bench's job: one set of batches and settings on disk for every worker.

    arrays, task, source = load_arrays(args)     # a windows folder, else a SUMO run
    write_job(arrays, task, args, work)         # work/job.json + work/batches.npz
    job, cfg, batches = read_job(work)          # in each worker (JAX, torch)

Shared by bench/forecaster.py (the CPU bench, JAX vs torch) and bench/device (the GPU
bench): the same batches, the same optimiser settings (TCFG: train.py's SGDR Adam), the
same timing rule (`timed`: the median of repeats).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import ml_collections
import numpy as np

from cotdrive_jax.data import forecast_inputs, simulate
from cotdrive_jax.data.tasks import get_task
from cotdrive_jax.data.windows import make_windows, split_windows

TRAIN_BATCH, INFER_BATCH, INFER_BATCHES = 64, 128, 10
PROFILE_STEPS = 3  # train steps traced by each side's profiler for the time breakdown
DEFAULT_DATA = Path("/tmp/lead/hw")
TCFG = {"lr": 1e-3, "lr_min": 1e-5, "restart_epochs": 1.0, "clip_norm": 10.0, "b1": 0.9,
        "b2": 0.999, "steps_per_epoch": 100, "alpha": 0.5}


def load_arrays(args):
    """(train-split arrays with text fields, task, source) from a folder or a simulation."""
    windows, text = args.windows, args.text
    if windows is None and (DEFAULT_DATA / "windows" / "meta.json").exists():
        windows, text = DEFAULT_DATA / "windows", DEFAULT_DATA / "text" / "highway"
    if windows:
        text = str(text) if text else None
        arrays = forecast_inputs.forecast_arrays(windows, text, "train", text_dim=384)
        return arrays, forecast_inputs.task_of(windows), f"{windows} (train split)"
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
    # why: the model package loads flax and JAX; the torch worker imports this module
    # (read_job) and must not load them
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
