"""Data-layer throughput: SUMO simulation, windows from tracks, grain batches.

    python bench/data_pipeline.py [--minutes 30] [--out bench/results/data_pipeline.json]

Measures, in one process and one run:
- SUMO (libsumo, in process) simulated seconds per wall second, highway and urban;
- windows per second cut from the tracks of a `--minutes` highway recording (the
  tracks are read back from the highD files the simulator wrote, then windowed; read
  time is reported separately), with the peak memory of that step; urban likewise;
- grain batches per second at batch 64 from the in-memory source and from the TFDS
  ArrayRecord build of the same windows.
Prints a table and writes JSON (atomically). Target: >= 50,000 windows/s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cotdrive_jax.data import pipeline, simulate, store  # noqa: E402
from cotdrive_jax.data.array_source import ArraySource  # noqa: E402
from cotdrive_jax.data.prepare import prepare  # noqa: E402
from cotdrive_jax.data.readers import read_source  # noqa: E402
from cotdrive_jax.data.tasks import get_task  # noqa: E402
from cotdrive_jax.data.tfds_builders import load_tfds_source  # noqa: E402
from cotdrive_jax.data.windows import make_windows  # noqa: E402
from cotdrive_jax.io_utils import write_json  # noqa: E402


def best_of(fn, repeats):
    times = []
    out = None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), float(np.median(times)), out


def batches_per_s(source, *, batch, n_batches, worker_count=0):
    loader = pipeline.make_loader(source, batch_size=batch, shuffle=True, seed=0,
                                  worker_count=worker_count)
    it = iter(loader)
    next(it)  # warm-up: threads, first reads
    t = time.perf_counter()
    for _ in range(n_batches):
        b = next(it)
    dt = time.perf_counter() - t
    assert b["hist"].shape[0] == batch
    return n_batches / dt


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=30.0, help="highway recording length")
    p.add_argument("--sim-minutes", type=float, default=5.0,
                   help="minutes simulated for the sim-speed rows")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batches", type=int, default=200)
    p.add_argument("--out", default=str(Path(__file__).parent / "results/data_pipeline.json"))
    args = p.parse_args(argv)

    rows = []
    work = Path(tempfile.mkdtemp(prefix="bench_data_"))

    urban = simulate.simulate_urban(args.sim_minutes, seed=0, progress=False)
    rows.append(("SUMO urban (2 Hz record)", urban.meta["simulated_s"] / urban.meta["wall_s"],
                 "sim-s/wall-s", None))

    scenes = work / "scenes"
    hw = simulate.run_highway(scenes, args.minutes, seed=0, progress=False)
    rows.append((f"SUMO highway, {args.minutes:g} min (10 Hz record)",
                 hw.meta["simulated_s"] / hw.meta["wall_s"], "sim-s/wall-s", None))

    t = time.perf_counter()
    table = read_source("highd", scenes)
    read_s = time.perf_counter() - t
    rows.append(("read highD files -> track table", len(table) / read_s, "rows/s", None))

    task = get_task("highway")
    best, median, w = best_of(lambda: make_windows(table, task, seed=0), args.repeats)
    n_windows = len(w["lat"])
    rows.append((f"windows from tracks ({n_windows} windows), median of {args.repeats}",
                 n_windows / median, "windows/s", 50_000))
    rows.append(("  same, best of the repeats", n_windows / best, "windows/s", None))
    out_mb = sum(v.nbytes for v in w.values()) / 2**20
    del w
    tracemalloc.start()
    make_windows(table, task, seed=0)
    peak_mb = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    rows.append(("  peak memory while cutting them (numpy, tracemalloc)", peak_mb, "MiB", None))
    rows.append(("  of which the windows themselves", out_mb, "MiB", None))

    urban_task = get_task("urban")
    best_u, median_u, wu = best_of(lambda: make_windows(urban, urban_task, seed=0),
                                   args.repeats)
    rows.append((f"urban windows from tracks ({len(wu['lat'])} windows), median",
                 len(wu["lat"]) / median_u, "windows/s", None))
    del wu

    prepared = work / "windows"
    prepare(source="highd", path=scenes, task="highway", out=prepared, seed=0)
    mem = ArraySource.from_dir(prepared, "train")
    rows.append(("grain batch 64, in-memory source",
                 batches_per_s(mem, batch=64, n_batches=args.batches), "batches/s", None))
    tf_src = load_tfds_source(prepared / "tfds", "train")
    rows.append(("grain batch 64, TFDS ArrayRecord source",
                 batches_per_s(tf_src, batch=64, n_batches=max(20, args.batches // 4)),
                 "batches/s", None))

    meta = store.load_meta(prepared)
    shutil.rmtree(work, ignore_errors=True)
    result = {
        "benchmark": "data_pipeline",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "python": platform.python_version()},
        "args": vars(args),
        "windows": meta["counts"],
        "rows": [{"name": n, "value": v, "unit": u, "target": tg} for n, v, u, tg in rows],
    }
    write_json(args.out, result)
    print(f"\n{'measure':55s} {'value':>12s}  unit          target")
    for n, v, u, tg in rows:
        mark = "" if tg is None else (f">= {tg:,} {'ok' if v >= tg else 'MISSED'}")
        print(f"{n:55s} {v:12,.1f}  {u:12s}  {mark}")
    print(f"\nwrote {args.out}")
    print(json.dumps(meta["counts"]))


if __name__ == "__main__":
    main()
