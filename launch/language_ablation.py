"""The language ablation on real traffic (NGSIM US-101 as CommonRoad): does F_s help?

    python launch/language_ablation.py --data US101_SCENARIOS \
        --workdir runs/language_ablation --procs 2    # ~1.5 h on 2 cores, resumable

Four variants of the paper-size forecaster (`configs/ngsim.py`, `--epochs` epochs), each
trained with `--seeds` seeds on the same windows and scored on the test split:

    no_language         model.use_language=False (the paper's "no LI" ablation)
    history_teacher     F_s = MiniLM(annotation of the history-only analytic teacher)
    map_teacher         F_s = MiniLM(annotation of the map-aware calibrated teacher)
    map_teacher_fields  F_s = the map-aware annotation's parsed fields as numbers
                        (text/field_features.py): Maneuver, Risk and Future points

and the linear probe (text/probe.py) of each feature table against the history. Steps,
each skipped where its output exists (so a killed run picks up where it stopped):
prepare the windows (WORKDIR/windows), build both teachers' text with MiniLM features
(WORKDIR/text_map, WORKDIR/text_history), the fields table, the probe
(WORKDIR/probe.json), then the runs (`launch/sweep.py`'s run_one: train + evaluate in
WORKDIR/<variant>.seed<k>/). The table (mean and sample standard deviation over seeds of
RMSE at 1-5 s and AVG, the AVG gain over no_language) is printed, written to
WORKDIR/ablation.md and, with the probe and every run's metrics, to --json.

A difference counts as "beyond the seed spread" when the difference of the two variants'
mean AVG exceeds the sum of their standard deviations (both need 2 seeds or more).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import sweep  # noqa: E402  (launch/sweep.py: train + evaluate one run)

from cotdrive_jax import config_loader  # noqa: E402
from cotdrive_jax.data import store  # noqa: E402
from cotdrive_jax.metrics import markdown_table, table_columns  # noqa: E402
from cotdrive_jax.text.field_features import SLUG, encode_fields  # noqa: E402
from cotdrive_jax.text.probe import format_probe, probe  # noqa: E402

# --procs > 1: every run's XLA on one thread. Two runs of two threads each on 2 cores
# stall at every parallel op's barrier (a step took ~40x its quiet time at load 9).
ONE_THREAD = ("--xla_cpu_multi_thread_eigen=false", "intra_op_parallelism_threads=1")

VARIANTS = ("no_language", "history_teacher", "map_teacher", "map_teacher_fields")
TEXTS = {"history_teacher": "text_history", "map_teacher": "text_map",
         "map_teacher_fields": "text_map"}


def _run(cmd: list[str], log: Path) -> None:
    with log.open("a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        rc = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=REPO)
    if rc != 0:
        raise SystemExit(f"{cmd[2]} failed ({rc}); see {log}")


def minilm_slug(text_dir: Path) -> str:
    """The encoder features' folder (the one with features.json; `fields` has none)."""
    found = sorted(p.parent.name for p in (text_dir / "features").glob("*/features.json"))
    if len(found) != 1:
        raise SystemExit(f"{text_dir}/features: expected one encoder's features, found "
                         f"{found or 'none'}")
    return found[0]


def prepare_data(args, variants: list[str]) -> tuple[Path, dict[str, Path]]:
    """(windows, {text folder name: path}) with the feature tables `variants` need."""
    work = args.workdir
    windows = args.windows or work / "windows"
    if not (windows / "meta.json").is_file():
        if args.data is None:
            raise SystemExit("--data (the CommonRoad folder) or --windows is needed")
        print(f"preparing windows from {args.data} -> {windows}", flush=True)
        _run([sys.executable, "-m", "cotdrive_jax.data.prepare", "--source", "commonroad",
              "--path", str(args.data), "--task", "highway", "--out", str(windows),
              "--no-tfds"], work / "prepare.log")
    needed = {TEXTS[v] for v in variants if v in TEXTS}
    texts = {}
    for name, options in (("text_map", []), ("text_history", ["--option", "map=False"])):
        if name not in needed:
            continue
        out = work / name
        texts[name] = out
        if list((out / "features").glob("*/features.json")):
            continue
        print(f"annotating and encoding -> {out}", flush=True)
        limit = ["--limit", str(args.limit)] if args.limit else []
        _run([sys.executable, "-m", "cotdrive_jax.text.build_dataset", "--windows",
              str(windows), "--teacher", "analytic", *options, "--out", str(out),
              "--features", "--workers", str(args.workers), "--no-progress", *limit],
             work / f"{name}.log")
    if "map_teacher_fields" in variants and not (
            texts["text_map"] / "features" / SLUG / "stats.json").is_file():
        encode_fields(texts["text_map"])
    return windows, texts


PROBES = {"history_teacher (MiniLM)": ("history_teacher", "text_history", None),
          "map_teacher (MiniLM)": ("map_teacher", "text_map", None),
          "map_teacher (fields)": ("map_teacher_fields", "text_map", SLUG)}


def run_probes(windows: Path, texts: dict[str, Path], variants: list[str], out: Path
               ) -> dict:
    """The probe of each variant's feature table (cached per table in `out`)."""
    results = json.loads(out.read_text()) if out.is_file() else {}
    for name, (variant, text, slug) in PROBES.items():
        if variant not in variants or name in results:
            continue
        results[name] = probe(windows, texts[text], slug=slug or minilm_slug(texts[text]))
        out.write_text(json.dumps(results, indent=1) + "\n")
    return {k: results[k] for k in PROBES if k in results}


def overrides(variant: str, windows: Path, texts: dict[str, Path], seed: int,
              epochs: int) -> dict:
    o = {"data.windows": str(windows), "seed": seed, "train.epochs": epochs}
    if variant == "no_language":
        o.update({"model.use_language": False, "language.source": "none"})
    else:
        text = texts[TEXTS[variant]]
        slug = SLUG if variant == "map_teacher_fields" else minilm_slug(text)
        o.update({"data.text": str(text), "data.feature_slug": slug})
    return o


def summarise(reports: dict[str, list[dict]], columns: list[tuple[str, str]]) -> dict:
    """{variant: {key: {"mean", "std", "seeds"}}} and each variant's AVG gain over
    no_language, from {variant: [evaluate's model metrics per seed]}."""
    out: dict = {}
    for variant, runs in reports.items():
        out[variant] = {}
        for key, _ in columns:
            vals = np.array([r[key] for r in runs if r.get(key) is not None], float)
            out[variant][key] = {
                "mean": round(float(vals.mean()), 4) if len(vals) else None,
                "std": round(float(vals.std(ddof=1)), 4) if len(vals) > 1 else 0.0,
                "seeds": [round(float(v), 4) for v in vals]}
    base = out.get("no_language", {}).get("rmse_avg")
    for stats in out.values():
        avg = stats.get("rmse_avg")
        if not base or base["mean"] is None or avg is None or avg["mean"] is None:
            continue
        diff = base["mean"] - avg["mean"]
        spread = len(base["seeds"]) > 1 and len(avg["seeds"]) > 1  # else no spread known
        stats["gain_vs_no_language"] = {
            "avg_rmse_fraction": round(diff / base["mean"], 4),
            "beyond_seed_spread": (bool(abs(diff) > base["std"] + avg["std"]) if spread
                                   else None)}
    return out


def markdown(summary: dict, columns, cv: dict, probes: dict) -> str:
    head = ["variant", "seeds"] + [h for _, h in columns] + ["AVG gain vs none"]
    rows = [head, ["---"] * len(head)]
    for variant, stats in summary.items():
        cells = []
        for key, _ in columns:
            s = stats[key]
            cells.append("-" if s["mean"] is None else f"{s['mean']:.3f} ± {s['std']:.3f}")
        g = stats.get("gain_vs_no_language")
        beyond = g and {True: " (beyond spread)", False: " (within spread)",
                        None: " (no spread: 1 seed)"}[g["beyond_seed_spread"]]
        gain = "" if g is None or variant == "no_language" else (
            f"{100 * g['avg_rmse_fraction']:+.1f}%{beyond}")
        rows.append([variant, str(len(stats["rmse_avg"]["seeds"]))] + cells + [gain])
    rows.append(["constant velocity", ""] + ["-" if cv.get(k) is None else f"{cv[k]:.3f}"
                                         for k, _ in columns] + [""])
    probe_md = format_probe(probes)
    return (markdown_table(rows) + "\n\nLinear probe, test balanced accuracy (chance 1/3):\n\n"
            + probe_md)


def run_all(jobs: list[tuple[str, dict]], spec: str, args) -> list[dict]:
    """Train and evaluate every (name, overrides), `args.procs` at a time."""
    common = [sweep._flag(*config_loader.split_pair(kv)) for kv in args.set]
    if args.procs > 1:  # each run on one core: no thread pool shared across runs
        os.environ["XLA_FLAGS"] = " ".join(filter(None, [os.environ.get("XLA_FLAGS"),
                                                           *ONE_THREAD]))
    with concurrent.futures.ThreadPoolExecutor(max(1, args.procs)) as pool:
        futures = [pool.submit(sweep.run_one, spec, name, o, common, args.workdir, "test",
                               False) for name, o in jobs]
        for fut in concurrent.futures.as_completed(futures):
            res = fut.result()
            print(f"  {res['name']}: {res['status']} ({res['seconds']:.0f} s)", flush=True)
    return [f.result() for f in futures]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=None,
                   help="folder of the NGSIM US-101 CommonRoad scenario files")
    p.add_argument("--windows", type=Path, default=None,
                   help="already prepared windows (instead of --data)")
    p.add_argument("--workdir", type=Path, required=True)
    p.add_argument("--config", default="configs/ngsim.py",
                   help="configs/FILE.py[:arg] or a packaged config's name[:arg]")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--epochs", type=int, default=4,
                   help="epochs per run (4: one cosine cycle of the config's SGDR)")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for every run (repeatable)")
    p.add_argument("--limit", type=int, default=0, help="windows per split to annotate "
                   "(0: all; the rest train without language)")
    p.add_argument("--workers", type=int, default=2, help="teacher / encoder processes")
    p.add_argument("--procs", type=int, default=1,
                   help="runs at a time (each then on one XLA thread)")
    p.add_argument("--json", type=Path, default=REPO / "bench/results/language_ablation.json")
    p.add_argument("--report-only", action="store_true",
                   help="tabulate the runs finished so far; build, train and probe nothing")
    args = p.parse_args(argv)
    args.workdir = args.workdir.resolve()
    args.workdir.mkdir(parents=True, exist_ok=True)
    spec = config_loader.absolute_spec(args.config)
    variants = [v for v in args.variants.split(",") if v]
    if unknown := sorted(set(variants) - set(VARIANTS)):
        raise SystemExit(f"--variants {unknown}: choose from {VARIANTS}")

    t0 = time.perf_counter()
    if args.report_only:  # what has finished so far: nothing is built, trained or probed
        windows = args.windows or args.workdir / "windows"
        texts = {n: args.workdir / n for n in ("text_map", "text_history")}
        cached = args.workdir / "probe.json"
        probes = json.loads(cached.read_text()) if cached.is_file() else {}
        names = [f"{v}.seed{seed}" for seed in range(args.seeds) for v in variants]
        jobs = [(n, {}) for n in names]
        runs = [{"name": n, "status": "reused" if (args.workdir / n / "eval" / "test.json")
                 .is_file() else "not finished"} for n in names]
    else:
        windows, texts = prepare_data(args, variants)
        probes = run_probes(windows, texts, variants, args.workdir / "probe.json")
        jobs = [(f"{v}.seed{seed}", overrides(v, windows, texts, seed, args.epochs))
                for seed in range(args.seeds) for v in variants]
        runs = run_all(jobs, spec, args)
    reports: dict[str, list[dict]] = {v: [] for v in variants}
    first = None
    for (name, _), res in zip(jobs, runs, strict=True):
        if res["status"] in ("ok", "reused"):
            rep = json.loads((args.workdir / name / "eval" / "test.json").read_text())
            reports[name.split(".")[0]].append(rep["model"])
            first = first or rep
    if first is None:
        raise SystemExit("no run finished; see the logs in " + str(args.workdir))
    columns = table_columns(first["task"])
    summary = summarise({v: r for v, r in reports.items() if r}, columns)
    text = markdown(summary, columns, first["constant_velocity"], probes)
    print(text)
    (args.workdir / "ablation.md").write_text(text + "\n")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({
        "data": str(args.data or windows), "config": args.config, "epochs": args.epochs,
        "seeds": args.seeds, "set": args.set,
        "windows": {s: len(store.load_split(windows, s)["lat"]) for s in ("train", "test")},
        "constant_velocity": {k: first["constant_velocity"].get(k) for k, _ in columns},
        "complete": all(r["status"] in ("ok", "reused") for r in runs),
        "summary": summary, "probe": probes, "runs": runs,
        "seconds": round(time.perf_counter() - t0, 1)}, indent=1) + "\n")
    return 0 if all(r["status"] in ("ok", "reused") for r in runs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
