"""Fit the analytic teacher's thresholds and driver-model parameters on a train split.

    python -m cotdrive_jax.text.calibrate --windows DIR --out calib.json
        [--also DIR2 [--also-lat-floor 0.72] [--penalty 10]]
        [--split train] [--limit 3000] [--passes 1] [--refine] [--no-map]
        [--eval-split test]

Search (documented in docs/teacher_calibration.md): coordinate descent from START (the
values the teacher was first tuned to on SUMO, its defaults up to analytic VERSION 5;
fixed here so that a rerun reproduces the fit whatever the defaults are now) over a
fixed grid per parameter (GRID below: lane-change intent from lateral velocity, a seen
change's age, the slight-drift and MOBIL incentives, the map's merge cue and lane
limits; IDM's acceleration, deceleration and headway scales, the desired speed, the
acceleration hand-over; the predicted-ratio thresholds of the accelerate/decelerate
rule; MOBIL politeness/threshold and gap acceptance; the Future's constant-velocity base
and lateral drift). Each parameter in turn takes the grid value that maximises

    score = kappa_lateral + kappa_longitudinal + 0.5 * (1 - mean(RMSE_teacher / RMSE_cv
            at 1 s and 3 s))

on the `--split` windows (`--limit` spread evenly over it), all others held; `--passes`
repeats the sweep. With `--also DIR2` (e.g. SUMO highway windows) the objective is the
score above on DIR minus `--penalty` x the shortfall of DIR2's lateral kappa (same split
and limit) below `--also-lat-floor`: DIR2 is a constraint (its lane-change agreement must
stay), not a second score to trade against DIR's. Only `reason()` runs (no text), so
one evaluation is a few seconds.
The same values hold for every scenario and location: nothing is keyed by recording.

The output JSON holds `params` (the fitted fields, a `--option params=FILE` for the
teacher), `default_params`, the search trace, and agreement tables (lateral/longitudinal
kappa, per-class recall, Future RMSE beside constant velocity) on the fit split and, with
`--eval-split`, on that split for the start and the fitted values (both folders).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cotdrive_jax.baselines import constant_velocity
from cotdrive_jax.data import store
from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL
from cotdrive_jax.text.agreement import agreement, spread_indices
from cotdrive_jax.text.facts import facts_from_split
from cotdrive_jax.text.teachers import analytic as an

INF = math.inf
# Where the search starts: the values the teacher was tuned to on SUMO highway traffic
# (AnalyticParams' defaults up to analytic VERSION 5), every field spelled out.
START: dict = {
    "mobil": {"politeness": 0.3, "threshold": 0.2, "b_safe": 4.0, "keep_right_bias": 0.2},
    "gaps": {"lead_min_m": 2.0, "lead_s": 0.5, "lag_min_m": 3.0, "lag_s": 0.6,
             "lag_closing_s": 1.5, "turn_critical_s": 4.5},
    "desired_frac": 0.05, "desired_accel_s": 3.0, "min_headway_s": 0.6, "accel_tau_s": 8.0,
    "lane_cue_mps": 0.2, "weak_cue_mps": 0.05, "weak_cue_incentive_mps2": -1.0,
    "mobil_predict_mps2": 2.5, "require_lane_evidence": True, "lane_change_s": 4.0,
    "lane_change_delay_s": 0.5, "drift_tau_s": 1.0, "turn_tau_s": 8.0, "turn_rise_gain": 1.0,
    "turn_total_deg": 90.0, "yield_ttc_s": 4.5, "committed_mps2": 0.5,
    "seen_change_max_s": INF, "pred_decel_ratio": 0.8, "pred_accel_ratio": 1.25,
    "idm_accel_scale": 1.0, "idm_decel_scale": 1.0, "idm_headway_scale": 1.0,
    "future_cv": False, "cv_correction": 1.0, "map_lane_limits": True, "merge_cue_mps": 0.1,
}
# Parameter -> grid. "mobil.x" / "gaps.x" address the nested driver-model parameters.
GRID: dict[str, tuple] = {
    "lane_cue_mps": (0.2, 0.3, 0.4, 0.5, 0.6, 0.8),
    "seen_change_max_s": (1.0, 2.0, 3.0, INF),
    "weak_cue_mps": (0.05, 0.1, 0.2, 0.3),
    "weak_cue_incentive_mps2": (-1.0, 0.0, 0.5, 1.0),
    "mobil_predict_mps2": (1.5, 2.5, 4.0, INF),
    "merge_cue_mps": (0.05, 0.1, 0.2, 0.3),
    "map_lane_limits": (True, False),
    "pred_decel_ratio": (0.8, 0.85, 0.9, 0.95),
    "pred_accel_ratio": (1.05, 1.1, 1.15, 1.25),
    "accel_tau_s": (2.0, 4.0, 8.0, 16.0),
    "desired_frac": (0.0, 0.05, 0.1),
    "desired_accel_s": (0.0, 1.5, 3.0, 6.0),
    "idm_accel_scale": (0.5, 1.0, 1.5),
    "idm_decel_scale": (0.5, 1.0, 1.5),
    "idm_headway_scale": (0.6, 0.8, 1.0),
    "min_headway_s": (0.3, 0.6, 1.0),
    "mobil.politeness": (0.0, 0.3, 0.6),
    "mobil.threshold": (0.1, 0.2, 0.5),
    "gaps.lag_s": (0.3, 0.6, 1.0),
    "future_cv": (False, True),
    "cv_correction": (0.5, 1.0),
    "drift_tau_s": (0.5, 1.0, 2.0, 4.0),
}
# `--refine`: one more sweep after the passes, past the edges GRID's fit ran into (the
# acceleration hand-over, IDM's acceleration, the lateral drift) and the Future's base.
REFINE: dict[str, tuple] = {
    "accel_tau_s": (1.0, 2.0, 3.0),
    "future_cv": (False, True),
    "cv_correction": (0.5, 1.0, 1.5),
    "idm_accel_scale": (0.25, 0.5),
    "drift_tau_s": (0.25, 0.5, 1.0),
}


def _set(p: an.AnalyticParams, name: str, value) -> an.AnalyticParams:
    if "." in name:
        group, field = name.split(".")
        return dataclasses.replace(p, **{group: dataclasses.replace(getattr(p, group),
                                                                    **{field: value})})
    return dataclasses.replace(p, **{name: value})


def _get(p: an.AnalyticParams, name: str):
    if "." in name:
        group, field = name.split(".")
        return getattr(getattr(p, group), field)
    return getattr(p, name)


class Problem:
    """Facts, map facts, labels, futures and the constant-velocity baseline of a split."""

    def __init__(self, windows: Path, split: str, limit: int | None, use_map: bool):
        self.task = store.task_from_meta(store.load_meta(windows))
        arrays = store.load_split(windows, split)
        self.indices = spread_indices(len(arrays["lat"]), limit)
        idx = self.indices
        self.facts = facts_from_split(arrays, self.task, idx)
        index = an.load_map_index(windows) if use_map else None
        self.maps = [index.for_facts(f) if index else None for f in self.facts]
        self.lat = np.asarray(arrays["lat"][idx], np.int64)
        self.lon = np.asarray(arrays["lon"][idx], np.int64)
        self.fut = np.asarray(arrays["fut"][idx], np.float64)
        self.fut_valid = np.asarray(arrays["fut_valid"][idx], bool)
        self.cv = constant_velocity(hist=arrays["hist"][idx], hist_valid=arrays["hist_valid"][idx],
                                    fut_steps=self.task.fut_steps, dt=self.task.dt)

    def evaluate(self, p: an.AnalyticParams) -> dict:
        rs = [an.reason(f, p, m) for f, m in zip(self.facts, self.maps, strict=True)]
        lat = agreement(true=self.lat, pred=[LATERAL.index(r.lateral) for r in rs],
                        classes=LATERAL)
        lon = agreement(true=self.lon, pred=[LONGITUDINAL.index(r.longitudinal) for r in rs],
                        classes=LONGITUDINAL)
        rmse = {}
        for j, h in enumerate(self.facts[0].horizons_s):
            step = int(round(h * self.task.rate_hz)) - 1
            ok = self.fut_valid[:, step]
            if step >= self.task.fut_steps or not ok.any():
                continue
            true = self.fut[ok, step]
            pred = np.array([[r.future[j][1], r.future[j][2]] for r in rs])[ok]
            rmse[f"{h}s"] = {
                "teacher": round(float(np.sqrt(((pred - true) ** 2).sum(1).mean())), 3),
                "constant_velocity": round(float(np.sqrt(((self.cv[ok, step] - true) ** 2)
                                                         .sum(1).mean())), 3),
                "n": int(ok.sum())}
        ratio = [rmse[h]["teacher"] / max(rmse[h]["constant_velocity"], 1e-6)
                 for h in ("1s", "3s") if h in rmse]
        score = lat.kappa + lon.kappa + 0.5 * (1.0 - float(np.mean(ratio)) if ratio else 0.0)
        return {"score": round(score, 4), "lateral": lat.to_dict(), "longitudinal": lon.to_dict(),
                "future_rmse_m": rmse, "windows": len(rs)}


class Joint:
    """The objective over two folders: `primary`'s score minus `penalty` x the shortfall
    of each `also` problem's lateral kappa below `lat_floor`."""

    def __init__(self, primary: Problem, also: Sequence[Problem], *, lat_floor: float,
                 penalty: float):
        self.primary, self.also = primary, list(also)
        self.lat_floor, self.penalty = lat_floor, penalty

    def evaluate(self, p: an.AnalyticParams) -> dict:
        e = self.primary.evaluate(p)
        others = [a.evaluate(p) for a in self.also]
        short = sum(max(0.0, self.lat_floor - o["lateral"]["kappa"]) for o in others)
        return {**e, "score": round(e["score"] - self.penalty * short, 4),
                "primary_score": e["score"], "also": others,
                "also_lat_kappa": [round(o["lateral"]["kappa"], 4) for o in others]}


def start_params() -> an.AnalyticParams:
    return an.params_from_dict(START)


def _jsonable(v):
    if isinstance(v, float) and math.isinf(v):
        return None  # params_from_dict reads null as infinity
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    return v


def params_dict(p: an.AnalyticParams) -> dict:
    return _jsonable(dataclasses.asdict(p))


def search(problem: Problem, start: an.AnalyticParams, *, passes: int = 1,
           grid: dict[str, tuple] = GRID, log=print) -> tuple[an.AnalyticParams, list]:
    best = start
    best_eval = problem.evaluate(best)
    trace = [{"step": "start", "score": best_eval["score"]}]
    log(f"start: score {best_eval['score']:.4f}")
    for k in range(passes):
        for name, values in grid.items():
            evals = {}
            for v in values:
                evals[v] = (best_eval if v == _get(best, name)
                            else problem.evaluate(_set(best, name, v)))
            scores = {v: e["score"] for v, e in evals.items()}
            v_best = max(values, key=lambda v: (scores[v], v == _get(best, name)))
            if v_best != _get(best, name):
                best = _set(best, name, v_best)
                best_eval = evals[v_best]
            step = {"pass": k + 1, "param": name, "scores": {str(v): s for v, s in
                                                             scores.items()},
                    "chosen": _jsonable(v_best), "score": best_eval["score"]}
            if "also_lat_kappa" in best_eval:
                step["also_lat_kappa"] = best_eval["also_lat_kappa"]
            trace.append(step)
            log(f"pass {k + 1} {name:26} -> {v_best!r:8} score {best_eval['score']:.4f}"
                + (f" (also lat kappa {best_eval['also_lat_kappa']})"
                   if "also_lat_kappa" in best_eval else ""))
    return best, trace


def _summary(name: str, e: dict) -> str:
    rm = e["future_rmse_m"]
    fut = " ".join(f"{h} {v['teacher']:.2f}/{v['constant_velocity']:.2f}" for h, v in rm.items())
    return (f"  {name:8} lat kappa {e['lateral']['kappa']:.3f}  lon kappa "
            f"{e['longitudinal']['kappa']:.3f}  Future RMSE teacher/cv {fut}")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cotdrive_jax.text.calibrate",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--windows", required=True, type=Path, help="prepared windows folder")
    ap.add_argument("--also", action="append", type=Path, default=[], metavar="DIR2",
                    help="a second windows folder whose lateral kappa is a constraint "
                         "(repeatable)")
    ap.add_argument("--also-lat-floor", type=float, default=0.72,
                    help="lateral kappa each --also folder must keep (default 0.72)")
    ap.add_argument("--penalty", type=float, default=10.0,
                    help="score lost per unit of lateral kappa below the floor")
    ap.add_argument("--out", required=True, type=Path, help="calibration JSON")
    ap.add_argument("--split", default="train", help="the split the fit sees")
    ap.add_argument("--limit", type=int, default=3000, help="windows spread over the split "
                    "(0: all)")
    ap.add_argument("--passes", type=int, default=1)
    ap.add_argument("--refine", action="store_true", help="then one sweep of REFINE")
    ap.add_argument("--no-map", action="store_true", help="fit the history-only teacher")
    ap.add_argument("--eval-split", default=None, help="also report this split (e.g. test)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    limit = args.limit or None
    use_map = not args.no_map
    problem = Problem(args.windows, args.split, limit, use_map)
    if args.also:
        problem = Joint(problem, [Problem(d, args.split, limit, use_map) for d in args.also],
                        lat_floor=args.also_lat_floor, penalty=args.penalty)
    start = start_params()
    fitted, trace = search(problem, start, passes=args.passes, grid=GRID)
    if args.refine:
        fitted, more = search(problem, fitted, grid=REFINE)
        trace += [{**t, "refine": True} for t in more]
    score = "kappa_lat + kappa_lon + 0.5 * (1 - mean(teacher/cv RMSE at 1 s, 3 s))"
    if args.also:
        score += (f" on --windows - {args.penalty:g} x sum over --also of max(0, "
                  f"{args.also_lat_floor:g} - kappa_lat)")
    out = {"windows": str(args.windows), "also": [str(d) for d in args.also],
           "also_lat_floor": args.also_lat_floor if args.also else None,
           "penalty": args.penalty if args.also else None,
           "split": args.split, "limit": limit, "map": use_map, "passes": args.passes,
           "grid": {k: [_jsonable(v) for v in vs] for k, vs in GRID.items()},
           "refine": ({k: [_jsonable(v) for v in vs] for k, vs in REFINE.items()}
                      if args.refine else None),
           "score": score, "params": params_dict(fitted), "start_params": params_dict(start),
           "default_params": params_dict(an.AnalyticParams()),
           "fit": {"start": problem.evaluate(start), "fitted": problem.evaluate(fitted)},
           "trace": trace}
    print("fit split " + args.split)
    for name in ("start", "fitted"):
        print(_summary(name, out["fit"][name]))
    if args.eval_split:
        out["eval"] = {"split": args.eval_split, "folders": []}
        for d in [args.windows, *args.also]:
            ev = Problem(d, args.eval_split, None, use_map)
            entry = {"windows": str(d), "start": ev.evaluate(start),
                     "fitted": ev.evaluate(fitted)}
            out["eval"]["folders"].append(entry)
            print(f"{d} {args.eval_split} ({entry['fitted']['windows']} windows)")
            for name in ("start", "fitted"):
                print(_summary(name, entry[name]))
    out["seconds"] = round(time.perf_counter() - t0, 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out} ({out['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
