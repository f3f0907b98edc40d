"""Scale: every stage on highD-size generated data, time and peak memory.

    python bench/scale.py --windows 500000 [--windows 6000000] [--train-steps 200]
                          [--text-windows 2000]
                          [--encode-windows 100] [--work /tmp/cotdrive_scale]
                          [--out bench/results/scale.json]

Data: distinct SUMO highway recordings, both carriageways (`simulate.run_highway`,
seeds 1, 2, ..., 10 recorded minutes each, written as highD files), as many as the
target window count needs; they are generated once into `--work` and reused for every
size (a size takes the first k recordings). Nothing is replicated: every recording is
its own simulation. Each stage runs in its own process; the parent samples the whole
process tree (the stage and any worker processes) every 0.2 s from /proc and reports
the peak of RSS and of RssAnon (anonymous memory: what the processes hold themselves;
page cache of memory-mapped files, which the kernel can drop, does not count).

Stages per size:
- `prepare`: windows, split, duplicates, leakage check, TFDS ArrayRecord shards;
- `text`: the analytic teacher on `--text-windows` windows per split of the full-size
  store (read memory-mapped), and `features`: MiniLM on the annotations of
  `--encode-windows` windows per split (each stage's wall time includes its start-up and
  model load; the steady rates, times 6M windows, are what full highD costs:
  docs/text_at_scale.md);
- `train`: `configs/sumo_highway.py` without language input, the first
  `--train-steps` steps from the memory-mapped store (and, at the smallest size only,
  `train_in_memory`: the same with `data.in_memory=True`, the in-memory baseline);
- `loader`: the training loader alone (bench/loader_rate.py), windows/s it delivers
  memory-mapped as training reads it (readahead off), with the kernel's readahead, with
  8 read threads (and in memory at the smallest size): what
  the data side can feed, apart from the model's step and the machine's other load;
- `evaluate`: the test split, streamed batch by batch, model and constant velocity.
Targets (issue 15): training peak RssAnon < 3 GB at every size and flat between sizes
(within 20%); prepare of 6M windows < 15 min on 2 cores; training samples/s at the
largest size within 10% of the in-memory figure at the smallest. `targets` in the JSON
holds each with its measured value.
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

from cotdrive_jax.data import simulate  # noqa: E402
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
    p.add_argument("--text-windows", type=int, default=2000,
                   help="windows per split for the teacher stage")
    p.add_argument("--encode-windows", type=int, default=100,
                   help="windows per split for the features (encoder) stage")
    p.add_argument("--work", default="/tmp/cotdrive_scale")
    p.add_argument("--per-recording", type=int, default=None,
                   help="windows per recording (default: measured on recording 1)")
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "scale.json"))
    p.add_argument("--stages", default="prepare,text,train,loader,evaluate",
                   help="stages to run (comma-separated); a size whose windows are "
                        "missing is prepared anyway")
    p.add_argument("--update", action="store_true",
                   help="keep the other stages' figures of --out, replace these")
    p.add_argument("--readme", action="store_true", help="write the table into README.md")
    p.add_argument("--table-only", action="store_true",
                   help="print (and with --readme write) the table of --out; run nothing")
    p.add_argument("--clean", action="store_true",
                   help="delete each size's outputs once measured (6M windows: ~35 GB)")
    args = p.parse_args(argv)
    if args.table_only:
        text = table(json.loads(Path(args.out).read_text()))
        print(text)
        if args.readme:
            write_readme(text)
        return
    sizes = sorted(args.windows or [500_000])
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
    stages = set(args.stages.split(","))
    old = json.loads(Path(args.out).read_text()) if args.update else {}
    results = {"machine": machine(), "minutes_per_recording": MINUTES,
               "data": "distinct SUMO highway recordings, both carriageways, highD files",
               "windows_per_recording": per, "train_steps": args.train_steps,
               "text_windows_per_split": args.text_windows,
               "encode_windows_per_split": args.encode_windows, "sizes": dict(old.get("sizes", {}))}
    for size in sizes:
        k = max(1, -(-size // per))
        scenes = subset(generate(work, k), k, work / f"src_{size}")
        prepared = work / f"windows_{size}"
        row: dict = {**old.get("sizes", {}).get(str(size), {}), "recordings": k}
        if "prepare" in stages or not (prepared / "meta.json").exists():
            row["prepare"] = run_measured(
                [sys.executable, "-m", "cotdrive_jax.data.prepare", "--source", "highd",
                 "--path", str(scenes), "--task", "highway", "--out", str(prepared),
                 "--force"], work / f"prepare_{size}.log")
        meta = json.loads((prepared / "meta.json").read_text())
        row["windows"] = meta["counts"]
        row["leakage"] = meta["leakage"]
        row["disk_bytes"] = sum(f.stat().st_size for f in prepared.rglob("*") if f.is_file())
        if "text" in stages:
            row.update(text_stages(prepared, work / f"text_{size}", args.text_windows,
                                   args.encode_windows, work))
        for name, extra in (("train", []), ("train_in_memory", ["--config.data.in_memory=True"])):
            if "train" not in stages or (name == "train_in_memory" and size != sizes[0]):
                continue
            train_dir = work / f"{name}_{size}"
            shutil.rmtree(train_dir, ignore_errors=True)
            row[name] = run_measured(
                [sys.executable, "-m", "cotdrive_jax.train", "--config",
                 str(ROOT / "configs" / "sumo_highway.py"), "--workdir", str(train_dir),
                 f"--config.data.windows={prepared}", "--config.language.source=none",
                 f"--config.train.max_steps={args.train_steps}", "--config.eval.figures=0",
                 *extra], work / f"{name}_{size}.log")
            summary = json.loads((train_dir / "summary.json").read_text())
            row[name]["samples_per_s"] = summary.get("samples_per_s")
            row[name]["steps"] = summary.get("steps")
        if "loader" in stages:
            row["loader"] = loader_rates(prepared, work, size, size == sizes[0])
        if "evaluate" in stages:
            row["evaluate"] = run_measured(
                [sys.executable, "-m", "cotdrive_jax.evaluate", "--workdir",
                 str(work / f"train_{size}"), "--figures", "0"], work / f"evaluate_{size}.log")
            report = json.loads((work / f"train_{size}" / "eval" / "test.json").read_text())
            row["evaluate"]["windows"] = report["windows"]
            row["evaluate"]["windows_per_s"] = round(report["windows"] / report["seconds"], 1)
            row["evaluate"]["rmse_avg"] = report["model"].get("rmse_avg")
        results["sizes"][str(size)] = row
        results["targets"] = targets(results)
        if args.clean:
            for d in work.glob(f"*_{size}*"):
                if d.is_dir() and not d.name.startswith("src_"):
                    shutil.rmtree(d)
        write_json(args.out, results)
        print(table(results))
    if args.readme:
        write_readme(table(results))


def text_stages(prepared: Path, out: Path, limit: int, encode: int, work: Path) -> dict:
    """The teacher on `limit` windows per split; the encoder on the annotations of
    `encode` windows per split (MiniLM is ~50x slower than the teacher)."""
    row = {}
    for stage, folder, n in (("text", out, limit), ("features", Path(f"{out}_enc"), encode)):
        teach = run_measured(
            [sys.executable, "-m", "cotdrive_jax.text.build_dataset", "--windows",
             str(prepared), "--teacher", "analytic", "--out", str(folder), "--limit",
             str(n), "--force", "--no-progress"], work / f"{folder.name}.log")
        records = sum(1 for s in ("train", "val", "test") if (folder / f"{s}.jsonl").exists()
                      for _ in open(folder / f"{s}.jsonl"))
        if stage == "text":
            row["text"] = {**teach, "windows": records}
            continue
        row["features"] = run_measured(
            [sys.executable, "-m", "cotdrive_jax.text.features", "--dataset", str(folder),
             "--no-progress"], work / f"{folder.name}_features.log")
        row["features"]["texts"] = records
    return row


def loader_rates(prepared: Path, work: Path, size: int, in_memory: bool) -> dict:
    """bench/loader_rate.py: the loader alone, memory-mapped as training reads it (no
    readahead, the prefetch thread), with the kernel's readahead, with 8 read threads
    (and in memory at the smallest size)."""
    out = {}
    runs = [("mapped", []), ("mapped_readahead", ["--readahead"]),
            ("mapped_8_threads", ["--read-threads", "8"])]
    if in_memory:
        runs.append(("in_memory", ["--in-memory"]))
    for name, extra in runs:
        log = work / f"loader_{name}_{size}.log"
        stage = run_measured([sys.executable, str(ROOT / "bench" / "loader_rate.py"),
                              "--windows", str(prepared), *extra], log)
        stage.update(json.loads(log.read_text().strip().splitlines()[-1]))
        out[name] = stage
    return out


def targets(results: dict) -> dict:
    """Issue 15's targets with the measured values (None where not measured yet)."""
    gib = 1 << 30
    rows = list(results["sizes"].values())
    small, large = rows[0], rows[-1]
    anon = [r["train"]["rss_anon"] for r in rows]
    n_large = sum(large["windows"].values())
    out = {"train_rss_anon_gib_max": {"value": round(max(anon) / gib, 3), "target": "< 3",
                                      "met": max(anon) < 3 * gib},
           "train_rss_anon_growth": {"value": round(anon[-1] / anon[0], 3),
                                     "target": "<= 1.2", "met": anon[-1] <= 1.2 * anon[0]}}
    if n_large >= 5_000_000:
        out["prepare_6m_minutes"] = {"value": round(large["prepare"]["seconds"] / 60, 1),
                                     "target": "< 15",
                                     "met": large["prepare"]["seconds"] < 15 * 60}
    base = small.get("train_in_memory", {}).get("samples_per_s")
    got = large["train"].get("samples_per_s")
    if base and got:
        out["train_samples_per_s_vs_in_memory"] = {
            "value": round(got / base, 3), "target": ">= 0.9", "met": got >= 0.9 * base}
    return out


def table(results: dict) -> str:
    """Stages down, sizes across; then the targets with their measured values."""
    gib = 1 << 30
    rows = list(results["sizes"].values())

    def mem(stage):
        return f"{stage['rss_anon'] / gib:.2f} / {stage['rss'] / gib:.2f} GiB"

    def cell(row, stage, fn):
        return fn(row[stage]) if stage in row else "-"

    lines = ["| stage | " + " | ".join(f"{sum(r['windows'].values()):,} windows "
                                         f"({r['recordings']} recordings)" for r in rows)
             + " |", "|---" * (len(rows) + 1) + "|"]
    spec = [
        ("prepare: wall, peak RssAnon / RSS", "prepare",
         lambda st: f"{st['seconds']:.0f} s, {mem(st)}"),
        ("store on disk (windows + ArrayRecord)", None,
         lambda r: f"{r['disk_bytes'] / gib:.1f} GiB"),
        (f"teacher, {results.get('text_windows_per_split')} windows per split "
         "(wall incl. start-up)", "text",
         lambda st: f"{st['windows'] / st['seconds']:.0f} windows/s, {mem(st)}"),
        (f"MiniLM, {results.get('encode_windows_per_split')} windows per split "
         "(wall incl. model load)", "features",
         lambda st: f"{st['texts'] / st['seconds']:.1f} texts/s, {mem(st)}"),
        (f"train {results['train_steps']} steps, memory-mapped", "train",
         lambda st: f"{st.get('samples_per_s') or 0:.0f} samples/s, {mem(st)}"),
        (f"train {results['train_steps']} steps, in memory", "train_in_memory",
         lambda st: f"{st.get('samples_per_s') or 0:.0f} samples/s, {mem(st)}"),
        ("loader alone: mapped / with readahead / 8 threads (in memory)", "loader",
         lambda st: " / ".join(f"{st[k]['windows_per_s']:,.0f}" for k in
                               ("mapped", "mapped_readahead", "mapped_8_threads") if k in st)
         + (f" ({st['in_memory']['windows_per_s']:,.0f})" if "in_memory" in st else "")
         + " windows/s"),
        ("evaluate the test split, streamed", "evaluate",
         lambda st: f"{st['windows_per_s']:.0f} windows/s, {mem(st)}"),
    ]
    for name, stage, fn in spec:
        cells = [fn(r) if stage is None else cell(r, stage, fn) for r in rows]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "| target (issue 15) | measured | |", "|---|---|---|"]
    for name, t in (results.get("targets") or {}).items():
        lines.append(f"| {name} {t['target']} | {t['value']} | "
                     f"{'met' if t['met'] else 'not met'} |")
    return "\n".join(lines)


def write_readme(text: str, readme: Path = ROOT / "README.md") -> None:
    """The table between README's scale markers."""
    start, end = "<!-- scale:start -->", "<!-- scale:end -->"
    doc = readme.read_text()
    if start not in doc or end not in doc:
        raise SystemExit(f"{readme}: no {start} ... {end} markers")
    head, rest = doc.split(start, 1)
    readme.write_text(head + start + "\n" + text + "\n" + end + rest.split(end, 1)[1])


if __name__ == "__main__":
    main()
