"""Text at full size: measured rates of the two text stages, and what full highD costs.

    python bench/text_scale.py --windows DIR [--encode-texts 600] [--work DIR]
        [--out bench/results/text_scale.json]

Measures on this machine, on a prepared windows folder (e.g. 2 minutes of simulated
highway prepared with --no-tfds, ~10k windows):
- the analytic teacher (text.build_dataset, every window of every split, end to end:
  facts, dialogue, records written resumably) with 1 process and with --workers 2; the
  2-process build must be byte-identical to the 1-process one;
- the share of duplicate annotation texts (what the encoder's content-hash dedup saves);
- the shipped MiniLM (text.encoder, the encode call features.FeatureCache makes) on
  `--encode-texts` distinct annotations, warm (after a warm-up pass over a length-spread
  subset), with 1 process and with 2 processes started together (each its half);
  float32, and whatever `--dtype auto` resolves to here;
- the load on the machine before and after (load average, busiest other processes),
  since these rates depend on it.
Then extrapolates (clearly marked) to full highD (6M windows) and Highway-Text's 6,606
scenes, prints the table and writes the raw measurements as JSON (atomically).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cotdrive_jax.dtypes import resolve_dtype  # noqa: E402
from cotdrive_jax.io_utils import write_json  # noqa: E402
from cotdrive_jax.text.agreement import spread_indices  # noqa: E402
from cotdrive_jax.text.jsonl import iter_jsonl  # noqa: E402

FULL_HIGHD_WINDOWS = 6_000_000
PAPER_SCENES = 6_606


def load_snapshot() -> dict:
    """Load average and the busiest processes that are not this benchmark."""
    me = {os.getpid(), os.getppid()}
    ps = subprocess.run(["ps", "-eo", "pid,pcpu,etimes,comm", "--sort=-pcpu"],
                        capture_output=True, text=True).stdout.splitlines()[1:]
    busy = []
    for line in ps:
        pid, pcpu, etimes, comm = line.split(None, 3)
        if int(pid) not in me and float(pcpu) >= 5 and comm != "ps":
            busy.append({"pid": int(pid), "cpu_percent": float(pcpu), "command": comm})
    return {"time": time.strftime("%H:%M:%S"), "loadavg_1_5_15": os.getloadavg(),
            "busy_processes": busy[:6]}


def _machine_busy() -> float:
    """CPU-seconds all processes on the machine have used since boot (/proc/stat)."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return (sum(fields[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def _our_cpu() -> float:
    # why: POSIX-only, read where the peak is reported
    import resource

    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(
        resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


class Stage:
    """Wall time, this benchmark's CPU-seconds (itself and its finished children) and
    the other processes' mean load in cores over a stage."""

    def __enter__(self):
        self.t, self.busy, self.ours = time.perf_counter(), _machine_busy(), _our_cpu()
        return self

    def __exit__(self, *exc):
        self.wall = time.perf_counter() - self.t
        self.cpu = _our_cpu() - self.ours
        self.others = max(0.0, (_machine_busy() - self.busy - self.cpu) / self.wall)

    def record(self, n: int, unit: str) -> dict:
        return {"seconds": round(self.wall, 2), f"{unit}_per_s": round(n / self.wall, 2),
                "cpu_seconds": round(self.cpu, 2),
                f"{unit}_per_cpu_second": round(n / max(self.cpu, 1e-9), 2),
                "other_processes_cores": round(self.others, 2)}


def teacher_rates(windows: Path, work: Path) -> dict:
    # why: build_dataset loads JAX (text.features); only this step
    from cotdrive_jax.text.build_dataset import build_text_dataset

    out = {}
    for procs in (1, 2):
        dest = work / f"teacher_{procs}"
        shutil.rmtree(dest, ignore_errors=True)
        with Stage() as st:
            meta = build_text_dataset(windows=windows, out=dest, progress=False,
                                      workers=procs)
        n = sum(meta["counts"].values())
        out[procs] = {"windows": n, **st.record(n, "annotations")}
        print(f"analytic teacher, {procs} process(es): {n} windows in {st.wall:.1f} s = "
              f"{n / st.wall:.0f}/s ({n / st.cpu:.0f} per CPU-second; other processes "
              f"used {st.others:.2f} cores)", flush=True)
    same = all((work / "teacher_1" / f"{s}.jsonl").read_bytes()
               == (work / "teacher_2" / f"{s}.jsonl").read_bytes()
               for s in ("train", "val", "test"))
    return {"processes": out, "two_process_output_identical": same}


def dedup_stats(dataset: Path) -> tuple[dict, list[str]]:
    """Distinct annotation texts per split and overall, and the distinct texts."""
    seen: dict[str, None] = {}
    per = {}
    for split in ("train", "val", "test"):
        local = set()
        n = 0
        for _, rec, _ in iter_jsonl(dataset / f"{split}.jsonl"):
            n += 1
            local.add(rec["annotation"])
            seen.setdefault(rec["annotation"])
        per[split] = {"records": n, "distinct": len(local),
                      "duplicate_share": round(1 - len(local) / max(n, 1), 4)}
    total = sum(v["records"] for v in per.values())
    stats = {"splits": per, "records": total, "distinct": len(seen),
             "duplicate_share": round(1 - len(seen) / max(total, 1), 4),
             "distinct_per_record": round(len(seen) / max(total, 1), 4)}
    return stats, list(seen)


def _warm_subset(texts: list[str], k: int = 128) -> list[str]:
    by_len = sorted(texts, key=len)
    step = max(1, len(by_len) // k)
    return by_len[::step][:k] + [by_len[-1]]


def _encode_worker(args) -> None:
    texts, dtype, barrier, queue = args
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    # why: the encoder loads JAX (the torch side's process never imports it)
    from cotdrive_jax.text.encoder import load_text_encoder

    enc = load_text_encoder(None, pool="max", dtype=dtype)
    enc.encode(_warm_subset(texts), batch_size=64)
    barrier.wait()
    t0, c0, b0 = time.perf_counter(), time.process_time(), _machine_busy()
    enc.encode(texts, batch_size=64)
    queue.put((time.perf_counter() - t0, time.process_time() - c0, b0, _machine_busy()))


def encoder_rates(texts: list[str], dtype: str) -> dict:
    """Warm texts/s of the shipped MiniLM with 1 process and with 2 started together."""
    ctx = multiprocessing.get_context("spawn")
    out = {}
    for procs in (1, 2):
        barrier, queue = ctx.Barrier(procs), ctx.Queue()
        jobs = [ctx.Process(target=_encode_worker,
                            args=((texts[i::procs], dtype, barrier, queue),))
                for i in range(procs)]
        for p in jobs:
            p.start()
        got = [queue.get() for _ in jobs]
        for p in jobs:
            p.join()
        wall, cpu = max(g[0] for g in got), sum(g[1] for g in got)
        span = max(g[3] for g in got) - min(g[2] for g in got)  # machine busy CPU-s
        others = max(0.0, (span - cpu) / wall)
        n = len(texts)
        out[procs] = {"texts": n, "seconds": round(wall, 2),
                      "texts_per_s": round(n / wall, 2), "cpu_seconds": round(cpu, 2),
                      "texts_per_cpu_second": round(n / cpu, 2),
                      "other_processes_cores": round(others, 2),
                      "per_process_seconds": [round(g[0], 2) for g in got]}
        print(f"MiniLM {dtype}, {procs} process(es): {n} texts in {wall:.1f} s = "
              f"{n / wall:.1f}/s ({n / cpu:.1f} per CPU-second; other processes used "
              f"{others:.2f} cores)", flush=True)
    return out


def hours(n: float, rate: float) -> float:
    return round(n / rate / 3600, 4)


def extrapolate(teacher: dict, encoder: dict, dedup: dict, cores: int = 2) -> list[dict]:
    """Hours of each stage at full size from the measured rates: as measured with 1 and
    2 processes on the shared machine, and projected for `cores` dedicated cores (the
    1-process rate per CPU-second x cores: both stages are independent per window /
    text, so processes scale until cores run out; a projection, not a measurement)."""
    rows = []
    distinct = dedup["distinct_per_record"]
    t1, e1 = teacher["processes"]["1"], encoder["1"]
    bases = [(f"measured, {p} process{'es' if p > 1 else ''} (shared machine)",
              teacher["processes"][str(p)]["annotations_per_s"],
              encoder[str(p)]["texts_per_s"]) for p in (1, 2)]
    bases.append((f"projected, {cores} dedicated cores", t1["annotations_per_cpu_second"]
                  * cores, e1["texts_per_cpu_second"] * cores))
    for what, n in (("full highD", FULL_HIGHD_WINDOWS), ("Highway-Text sample", PAPER_SCENES)):
        for basis, t_rate, e_rate in bases:
            rows.append({"dataset": what, "windows": n, "basis": basis,
                         "teacher_per_s": round(t_rate, 1), "teacher_hours": hours(n, t_rate),
                         "texts_to_encode": int(round(n * distinct)),
                         "encoder_per_s": round(e_rate, 2),
                         "encoder_hours": hours(n * distinct, e_rate)})
    return rows


def duration(h: float) -> str:
    return f"{h:,.1f} h" if h >= 1 else f"{h * 60:.1f} min" if h * 60 >= 1 else \
        f"{h * 3600:.0f} s"


def table(rows: list[dict]) -> str:
    lines = ["| data | windows | rate basis | analytic teacher (ann./s) | teacher time "
             "| distinct texts to encode | MiniLM fp32 (texts/s) | encoder time |",
             "|---|---:|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['dataset']} | {r['windows']:,} | {r['basis']} | "
                     f"{r['teacher_per_s']:,.0f} | {duration(r['teacher_hours'])} | "
                     f"{r['texts_to_encode']:,} | {r['encoder_per_s']:.1f} | "
                     f"{duration(r['encoder_hours'])} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--windows", type=Path, required=True)
    p.add_argument("--work", type=Path, default=Path("/tmp/text_scale_work"))
    p.add_argument("--encode-texts", type=int, default=600)
    p.add_argument("--out", type=Path, default=Path("bench/results/text_scale.json"))
    p.add_argument("--from-json", type=Path, default=None,
                   help="recompute the extrapolation and table from a saved result "
                        "(no measuring)")
    args = p.parse_args(argv)
    if args.from_json is not None:
        raw = json.loads(args.from_json.read_text())
        raw["extrapolated"] = extrapolate(raw["teacher"], raw["encoder"]["float32"],
                                          raw["dedup"])
        print(table(raw["extrapolated"]))
        write_json(args.out, raw)
        return

    before = load_snapshot()
    print(f"load before: {before}", flush=True)
    teacher = teacher_rates(args.windows, args.work)
    dedup, distinct = dedup_stats(args.work / "teacher_1")
    print(f"annotation texts: {dedup['records']} records, {dedup['distinct']} distinct "
          f"({dedup['duplicate_share']:.1%} duplicates)", flush=True)
    texts = [distinct[int(i)] for i in spread_indices(len(distinct), args.encode_texts)]
    auto = resolve_dtype("auto", what="text encoder")
    encoders = {"float32": encoder_rates(texts, "float32")}
    if auto != "float32":
        encoders[auto] = encoder_rates(texts, auto)
    after = load_snapshot()
    print(f"load after: {after}", flush=True)
    raw = json.loads(json.dumps({"teacher": teacher, "encoder": encoders}))  # str keys
    rows = extrapolate(raw["teacher"], raw["encoder"]["float32"], dedup)
    print("\nExtrapolated from the measured rates (not measured at that size):\n")
    print(table(rows))
    write_json(args.out, {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "python": platform.python_version()},
        "windows_dir": str(args.windows), "load_before": before, "load_after": after,
        "teacher": raw["teacher"], "dedup": dedup, "dtype_auto_resolves_to": auto,
        "encoder": raw["encoder"], "encoder_texts": len(texts),
        "extrapolated": rows,
        "note": "extrapolated rows = rates applied to 6M windows (full highD) and 6,606 "
                "scenes: as measured on the shared machine, and projected for dedicated "
                "cores (per-CPU-second rate x cores); texts to encode = windows x the "
                "distinct share measured on the bench folder; the machine was shared "
                "(load_before/after, other_processes_cores per stage)"})
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
