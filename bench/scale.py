"""Scale: prepare and training on highD-size generated data, time and peak memory.

    python bench/scale.py --windows 500000 [--windows 6000000] [--train-steps 200]
                          [--work /tmp/cotdrive_scale] [--out bench/results/scale.json]

Data: distinct SUMO highway recordings (`simulate.run_highway`, seeds 1, 2, ..., 10
recorded minutes each, highD files), as many as the target window count needs; they are
generated once into `--work` and reused for every size (a size takes the first k
recordings). Each stage runs in its own process; the parent samples the whole process
tree (the stage and any worker processes) every 0.2 s from /proc and reports the peak of
RSS and of RssAnon (anonymous memory: what the process holds itself; page cache of
memory-mapped files, which the kernel can drop, does not count).

Stages per size: `prepare` (windows, split, leakage check, TFDS ArrayRecord copy) and
`train` (`configs/sumo_highway.py`, no language input, the first `--train-steps` steps,
then the test evaluation, which streams the test split). Text and features at this size
are not measured here (see the README: the teacher and the encoder run on a sample).
Targets (issue 15): training peak RssAnon < 3 GB at every size and flat between sizes
(within 20%); prepare of 6M windows < 15 min on 2 cores; training samples/s at the
largest size within 10% of the smallest.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import machine  # noqa: E402

from cotdrive_jax.io_utils import write_json  # noqa: E402

MINUTES = 10.0


def _status(pid: int) -> dict[str, int]:
    out = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(("VmRSS:", "RssAnon:")):
                k, v = line.split(":", 1)
                out[k] = int(v.split()[0]) * 1024
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        pass
    return out


def _tree(pid: int) -> list[int]:
    """pid and its descendants (from /proc/*/stat parent ids)."""
    children: dict[int, list[int]] = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                ppid = int((p / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(p.name))
    out, todo = [], [pid]
    while todo:
        q = todo.pop()
        out.append(q)
        todo += children.get(q, [])
    return out


def run_measured(cmd: list[str], log: Path) -> dict:
    """Run cmd; wall seconds and peak RSS / RssAnon (bytes) of its process tree."""
    peak = {"rss": 0, "rss_anon": 0, "rss_anon_main": 0}
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT,
                                env={**os.environ, "HF_HUB_OFFLINE": "1"})
        done = threading.Event()

        def sample():
            while not done.is_set():
                stats = [_status(p) for p in _tree(proc.pid)]
                peak["rss"] = max(peak["rss"], sum(s.get("VmRSS", 0) for s in stats))
                peak["rss_anon"] = max(peak["rss_anon"],
                                       sum(s.get("RssAnon", 0) for s in stats))
                peak["rss_anon_main"] = max(peak["rss_anon_main"],
                                            stats[0].get("RssAnon", 0) if stats else 0)
                time.sleep(0.2)
        t = threading.Thread(target=sample, daemon=True)
        t0 = time.perf_counter()
        t.start()
        rc = proc.wait()
        wall = time.perf_counter() - t0
        done.set()
        t.join()
    if rc:
        raise RuntimeError(f"{' '.join(cmd)} failed ({rc}); see {log}")
    return {"seconds": round(wall, 1), **{k: int(v) for k, v in peak.items()}}


def generate(work: Path, recordings: int) -> Path:
    """work/scenes with `recordings` highD recordings (made once, extended as needed)."""
    from cotdrive_jax.data import simulate

    scenes = work / "scenes"
    scenes.mkdir(parents=True, exist_ok=True)
    for r in range(1, recordings + 1):
        if (scenes / f"{r:02d}_tracks.csv").exists():
            continue
        tmp = work / f"sim_{r}"
        simulate.run_highway(tmp, MINUTES, r, recording=r)
        for p in tmp.glob(f"{r:02d}_*.csv"):
            shutil.move(str(p), scenes / p.name)
        shutil.rmtree(tmp)
    return scenes


def subset(scenes: Path, recordings: int, out: Path) -> Path:
    """A folder of symlinks to the first `recordings` recordings."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    for r in range(1, recordings + 1):
        for p in scenes.glob(f"{r:02d}_*.csv"):
            (out / p.name).symlink_to(p)
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--windows", type=int, action="append", default=None,
                   help="target window count (repeatable; default 500000)")
    p.add_argument("--train-steps", type=int, default=200)
    p.add_argument("--work", default="/tmp/cotdrive_scale")
    p.add_argument("--per-recording", type=int, default=None,
                   help="windows per recording (default: measured on recording 1)")
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "scale.json"))
    args = p.parse_args(argv)
    sizes = args.windows or [500_000]
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    first = generate(work, 1)
    per = args.per_recording
    if per is None:  # windows per recording, from recording 1
        probe = subset(first, 1, work / "probe_src")
        run_measured([sys.executable, "-m", "cotdrive_jax.data.prepare", "--source", "highd",
                      "--path", str(probe), "--task", "highway", "--out",
                      str(work / "probe"), "--no-tfds"], work / "probe.log")
        meta = json.loads((work / "probe" / "meta.json").read_text())
        per = sum(meta["counts"].values())
    results = {"machine": machine(), "minutes_per_recording": MINUTES,
               "windows_per_recording": per, "train_steps": args.train_steps, "sizes": {}}
    for size in sizes:
        k = max(1, -(-size // per))
        scenes = subset(generate(work, k), k, work / f"src_{size}")
        prepared = work / f"windows_{size}"
        row: dict = {"recordings": k}
        row["prepare"] = run_measured(
            [sys.executable, "-m", "cotdrive_jax.data.prepare", "--source", "highd",
             "--path", str(scenes), "--task", "highway", "--out", str(prepared), "--force"],
            work / f"prepare_{size}.log")
        meta = json.loads((prepared / "meta.json").read_text())
        row["windows"] = meta["counts"]
        row["leakage"] = meta["leakage"]
        row["disk_bytes"] = sum(f.stat().st_size for f in prepared.rglob("*") if f.is_file())
        train_dir = work / f"train_{size}"
        shutil.rmtree(train_dir, ignore_errors=True)
        row["train"] = run_measured(
            [sys.executable, "-m", "cotdrive_jax.train", "--config",
             str(ROOT / "configs" / "sumo_highway.py"), "--workdir", str(train_dir),
             f"--config.data.windows={prepared}", "--config.language.source=none",
             f"--config.train.max_steps={args.train_steps}", "--config.eval.figures=0"],
            work / f"train_{size}.log")
        summary = json.loads((train_dir / "summary.json").read_text())
        row["train"]["samples_per_s"] = summary.get("samples_per_s")
        row["train"]["steps"] = summary.get("steps")
        results["sizes"][str(size)] = row
        write_json(args.out, results)
        print(table(results))
    print(table(results))


def table(results: dict) -> str:
    gib = 1 << 30
    lines = ["| windows | recordings | prepare s | prepare peak RssAnon / RSS (GiB) | "
             "train samples/s | train peak RssAnon / RSS (GiB) | disk (GiB) | leakage |",
             "|---|---|---|---|---|---|---|---|"]
    for row in results["sizes"].values():
        n = sum(row["windows"].values())
        pr, tr = row["prepare"], row["train"]
        lines.append(
            f"| {n:,} | {row['recordings']} | {pr['seconds']:.0f} | "
            f"{pr['rss_anon'] / gib:.2f} / {pr['rss'] / gib:.2f} | "
            f"{tr.get('samples_per_s') or 0:.0f} | {tr['rss_anon'] / gib:.2f} / "
            f"{tr['rss'] / gib:.2f} | {row['disk_bytes'] / gib:.1f} | "
            f"{row['leakage'].get('test', 0):.2%} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
