"""Forecaster throughput: training samples/s and the paper's inference measure.

    python bench/forecaster.py [--windows DIR --text DIR] [--ensemble 3x2] [--steps 20]
        [--out bench/results/forecaster.json]

Measures, in one process, for fp32 and bf16 compute (parameters f32):
- training samples/s at batch 64: the jitted pure train step of `cotdrive_jax.train`
  (Adam, stage-2 loss, gradient clipping), state donated, each step waited for; median of
  `--repeats` timed runs of `--steps` steps after compilation;
- inference time for 10 batches of 128 (the paper's measure: seconds for 1,280 windows),
  the jitted forward only, inputs already on the device; median of `--repeats`;
- compile time of each program, the parameter count.
Inputs: a prepared windows folder and its text dataset (`--windows`, `--text`) or, by
default, windows cut from a fresh 3-minute SUMO highway run with random unit-norm text
features (the encoder is frozen and its features cached, so they cost nothing here).
The side-by-side PyTorch comparison comes with the export issue (issue 6).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from common import ROOT, median_time, print_rows, result

TRAIN_BATCH, INFER_BATCH, INFER_BATCHES = 64, 128, 10


def load_arrays(args):
    """(train-split arrays with text fields, task) from a folder or a short simulation."""
    from cotdrive_jax.data import forecast_inputs

    if args.windows:
        text = str(args.text) if args.text else None
        arrays = forecast_inputs.forecast_arrays(args.windows, text, "train", text_dim=384)
        return arrays, forecast_inputs.task_of(args.windows), str(args.windows)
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


def bench_dtype(arrays, task, args, dtype: str) -> tuple[list, dict]:
    import jax
    import ml_collections

    from cotdrive_jax import sharding, train
    from cotdrive_jax.model import model_config

    cfg = model_config()
    cfg.hist_steps, cfg.fut_steps = task.hist_steps, task.fut_steps
    cfg.num_agents, cfg.text_dim = 1 + task.max_neighbours, arrays["text_feat"].shape[1]
    cfg.ensemble, cfg.dtype = args.ensemble, dtype
    tcfg = ml_collections.ConfigDict({"lr": 1e-3, "lr_min": 1e-5, "restart_epochs": 1.0,
                                      "clip_norm": 10.0, "b1": 0.9, "b2": 0.999})
    mesh = sharding.data_mesh(jax.devices()[:1])
    t = time.perf_counter()
    graphdef, params, rest = train.split_model(train.build_model(cfg, 0))
    init_s = time.perf_counter() - t
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    tx, _ = train.make_optimizer(tcfg, 100)
    state = jax.device_put(train.init_state(params, rest, tx), sharding.replicated(mesh))
    step = train.jit_train_step(train.make_train_step(graphdef, tx, alpha=0.5,
                                                      num_lon=cfg.num_lon), mesh)
    batches = [sharding.shard_batch(take(arrays, i * TRAIN_BATCH, TRAIN_BATCH), mesh)
               for i in range(args.steps)]
    rng = jax.random.key(0)

    t = time.perf_counter()
    state, m = step(state, batches[0], rng)
    jax.block_until_ready(m)
    train_compile = time.perf_counter() - t

    def run_train():
        nonlocal state
        for b in batches:
            state, m = step(state, b, rng)
            jax.block_until_ready(m)  # DESIGN.md 9: wait for each step, as train.py does

    train_s = median_time(run_train, args.repeats)
    loss = float(m["loss"])

    @jax.jit
    def forward(p, r, batch):
        from flax import nnx
        return nnx.merge(graphdef, p, r)(batch)

    infer = [sharding.shard_batch(take(arrays, i * INFER_BATCH, INFER_BATCH), mesh)
             for i in range(INFER_BATCHES)]
    p, r = state["params"], state["rest"]
    t = time.perf_counter()
    jax.block_until_ready(forward(p, r, infer[0]))
    infer_compile = time.perf_counter() - t

    def run_infer():
        for b in infer:
            out = forward(p, r, b)
        jax.block_until_ready(out)

    infer_s = median_time(run_infer, args.repeats)
    samples_s = args.steps * TRAIN_BATCH / train_s
    tag = f"ensemble {args.ensemble}, {dtype}"
    rows = [(f"train samples/s, batch {TRAIN_BATCH} ({tag})", samples_s, "samples/s", None),
            (f"inference, {INFER_BATCHES} batches of {INFER_BATCH} ({tag})", infer_s, "s", None),
            (f"  same, as windows/s ({tag})", INFER_BATCHES * INFER_BATCH / infer_s,
             "windows/s", None),
            (f"compile train step ({tag})", train_compile, "s", None),
            (f"compile forward ({tag})", infer_compile, "s", None)]
    info = {"params": n_params, "init_s": init_s, "final_loss": loss, "train_s": train_s,
            "infer_s": infer_s}
    return rows, info


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--windows", type=Path, default=None)
    p.add_argument("--text", type=Path, default=None)
    p.add_argument("--sim-minutes", type=float, default=3.0)
    p.add_argument("--ensemble", default="3x2")
    p.add_argument("--dtypes", default="float32,bfloat16")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "forecaster.json")
    args = p.parse_args(argv)
    from cotdrive_jax.io_utils import write_json

    arrays, task, source = load_arrays(args)
    rows, info = [], {}
    for dtype in args.dtypes.split(","):
        r, i = bench_dtype(arrays, task, args, dtype)
        rows += r
        info[dtype] = i
    params = next(iter(info.values()))["params"]
    rows.append((f"parameters (ensemble {args.ensemble})", params, "count", None))
    out = result(rows, source=source, info=info,
                 args={k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
                 notes=["one process, one device; PyTorch peers: issue 6 (export)"])
    write_json(args.out, out)
    print_rows(rows)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
