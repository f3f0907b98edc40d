"""Run a config's sweep locally and print one comparison table.

    python launch/sweep.py --config configs/sumo_highway.py --workdir runs/sweep_hw
    python launch/sweep.py --config highd:tiny --workdir /tmp/sw --procs 2 \
        --set train.epochs=1 --max-runs 2

The config file's `sweep(add)` calls `add(**{"model.ensemble": "3x2"})` once per run;
each run trains (`python -m cotdrive_jax.train --config SPEC --set KEY=VALUE ...`) in
WORKDIR/<run name>/ and is then evaluated (`python -m cotdrive_jax.evaluate`, figures off)
on --split. Runs go one after another, or --procs N at a time (separate processes; on a
small CPU they share its cores). Logs: WORKDIR/<run name>.log. A run whose evaluation
JSON exists is reused (its training resumes from its checkpoints otherwise), so an
interrupted sweep picks up where it stopped. The table (the paper's columns for the
task, plus minADE/minFDE/MR and samples/s) is printed and written to WORKDIR/sweep.md,
the numbers to WORKDIR/sweep.json.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def collect(config_path: str) -> list[dict]:
    """The override dicts of the config file's (or packaged name's) sweep(add), in order."""
    from cotdrive_jax.config_loader import load_config_module

    module = load_config_module(config_path)
    if not hasattr(module, "sweep"):
        raise SystemExit(f"{config_path} has no sweep(add)")
    runs: list[dict] = []
    module.sweep(lambda **kw: runs.append(dict(kw)))
    return runs


def run_name(overrides: dict) -> str:
    if not overrides:
        return "default"
    parts = [f"{k.split('.')[-1]}={v}" for k, v in overrides.items()]
    return re.sub(r"[^A-Za-z0-9=.,_+-]+", "_", ",".join(parts))


def _flag(key: str, value) -> str:
    return f"--set={key}={value}"


def check_overrides(spec: str, common: list[str], runs: list[dict]) -> None:
    """Every run's overrides applied to the config here, before any run starts: a
    misspelt key fails at once, naming the nearest key (config_loader)."""
    from cotdrive_jax.config_loader import load_config

    for r in runs:
        try:
            load_config(spec, [*common, *(f"{k}={v}" for k, v in r["overrides"].items())])
        except ValueError as e:
            raise SystemExit(f"run {r['name']}: {e}") from None


def run_one(spec: str, name: str, overrides: dict, common: list[str], root: Path,
            split: str, force: bool) -> dict:
    work = root / name
    result = work / "eval" / f"{split}.json"
    logf = root / f"{name}.log"
    t0 = time.perf_counter()
    if result.exists() and not force:
        return {"name": name, "overrides": overrides, "status": "reused",
                "seconds": 0.0, "log": str(logf)}
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    train = [sys.executable, "-m", "cotdrive_jax.train", f"--config={spec}",
             f"--workdir={work}", _flag("train.progress", False), *common,
             *(_flag(k, v) for k, v in overrides.items())]
    evaluate = [sys.executable, "-m", "cotdrive_jax.evaluate", "--workdir", str(work),
                "--split", split, "--figures", "0"]
    with open(logf, "a") as log:
        for cmd in (train, evaluate):
            log.write(f"$ {' '.join(cmd)}\n")
            log.flush()
            rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                 cwd=REPO)
            if rc != 0:
                return {"name": name, "overrides": overrides, "status": f"failed ({rc})",
                        "seconds": time.perf_counter() - t0, "log": str(logf)}
    return {"name": name, "overrides": overrides, "status": "ok",
            "seconds": time.perf_counter() - t0, "log": str(logf)}


def table(runs: list[dict], root: Path, split: str) -> tuple[str, dict]:
    from cotdrive_jax.metrics import markdown_table, table_columns

    reports = {}
    for r in runs:
        path = root / r["name"] / "eval" / f"{split}.json"
        if path.exists():
            reports[r["name"]] = json.loads(path.read_text())
    if not reports:
        return "(no run finished)", {}
    first = next(iter(reports.values()))
    cols = table_columns(first["task"])
    k = first.get("top_k")
    extra = [(f"minade_{k}", f"minADE_{k}"), (f"minfde_{k}", f"minFDE_{k}"), (f"mr_{k}",
                                                                              f"MR_{k}")]
    head = ["run"] + [h for _, h in cols + extra] + ["samples/s", "status"]
    lines = [head, ["---"] * len(head)]

    def cells(res):
        return ["-" if res.get(key) is None else f"{res[key]:.3f}" for key, _ in cols + extra]

    for r in runs:
        rep = reports.get(r["name"])
        summary_path = root / r["name"] / "summary.json"
        rate = "-"
        if summary_path.exists():
            s = json.loads(summary_path.read_text()).get("samples_per_s")
            rate = "-" if s is None else f"{s:.0f}"
        row = [r["name"]] + (cells(rep["model"]) if rep else ["-"] * (len(cols) + 3))
        lines.append(row + [rate, r["status"]])
    lines.append(["constant velocity"] + cells(first["constant_velocity"]) + ["", ""])
    return markdown_table(lines), reports


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True,
                   help="configs/FILE.py[:arg] or a packaged config's name[:arg]")
    p.add_argument("--workdir", required=True, type=Path, help="one folder per run inside")
    p.add_argument("--procs", type=int, default=1, help="runs at a time (processes)")
    p.add_argument("--split", default="test", choices=("val", "test"))
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for every run, e.g. train.epochs=2 (repeatable)")
    p.add_argument("--only", action="append", default=[], help="run names to run (repeatable)")
    p.add_argument("--max-runs", type=int, default=0, help="only the first N runs")
    p.add_argument("--force", action="store_true", help="re-evaluate finished runs")
    p.add_argument("--list", action="store_true", help="print the run names and stop")
    args = p.parse_args(argv)

    from cotdrive_jax import config_loader

    # The runs execute with cwd=REPO: resolve both paths against the caller's cwd here.
    try:
        args.config = config_loader.absolute_spec(args.config)
        for kv in args.set:
            config_loader.split_pair(kv)  # KEY=VALUE, else an error
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    args.workdir = args.workdir.resolve()
    overrides = collect(config_loader.split_spec(args.config)[0])
    runs = [{"name": run_name(o), "overrides": o} for o in overrides]
    if args.only:
        runs = [r for r in runs if r["name"] in args.only]
    if args.max_runs:
        runs = runs[: args.max_runs]
    if args.list:
        print("\n".join(r["name"] for r in runs))
        return 0
    check_overrides(args.config, args.set, runs)
    common = [f"--set={kv}" for kv in args.set]
    args.workdir.mkdir(parents=True, exist_ok=True)
    print(f"{len(runs)} runs of {args.config} in {args.workdir} ({args.procs} at a time)",
          flush=True)
    done = {}
    with concurrent.futures.ThreadPoolExecutor(max(1, args.procs)) as pool:
        futures = {pool.submit(run_one, args.config, r["name"], r["overrides"], common,
                               args.workdir, args.split, args.force): r["name"] for r in runs}
        for fut in concurrent.futures.as_completed(futures):
            res = fut.result()
            done[res["name"]] = res
            print(f"  {res['name']}: {res['status']} ({res['seconds']:.0f} s, log "
                  f"{res['log']})", flush=True)
    ordered = [done[r["name"]] for r in runs]
    text, reports = table(ordered, args.workdir, args.split)
    print(text)
    (args.workdir / "sweep.md").write_text(text + "\n")
    (args.workdir / "sweep.json").write_text(json.dumps(
        {"config": args.config, "split": args.split, "set": args.set, "runs": ordered,
         "results": {k: v["model"] for k, v in reports.items()}}, indent=1) + "\n")
    return 0 if all(r["status"] in ("ok", "reused") for r in ordered) else 1


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    raise SystemExit(main())
