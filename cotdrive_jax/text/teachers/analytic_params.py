"""The analytic teacher's parameters: `AnalyticParams`, and reading them from options.

    params = params_from_dict({"lane_cue_mps": 0.6, "mobil": {"politeness": 0.3}})
    params = params_from_dict(load_params("calibration.json"))

The defaults since analytic VERSION 6 were fitted on real traffic (text/calibrate.py;
docs/teacher_calibration.md). The parameters are part of the teacher's version string
(a hash of their values), so other parameters never pass for the same annotations.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from cotdrive_jax.text import driver_models as dm


@dataclasses.dataclass(frozen=True)
class AnalyticParams:
    # Defaults since VERSION 6: fitted on US-101 (NGSIM, CommonRoad) train windows with
    # SUMO highway's lateral kappa as a constraint (text/calibrate.py, its START holds the
    # SUMO-tuned values they replace; docs/teacher_calibration.md).
    mobil: dm.MobilParams = dm.MobilParams(politeness=0.6)
    gaps: dm.GapParams = dm.GapParams(lag_s=1.0)
    desired_frac: float = 0.0  # desired speed: current speed x (1 + this) ...
    desired_accel_s: float = 0.0  # ... + this many seconds of an observed acceleration
    min_headway_s: float = 0.3  # a driver's revealed headway is not taken below this
    accel_tau_s: float = 1.0  # observed acceleration hands over to IDM's within this
    lane_cue_mps: float = 0.8  # lateral speed that counts as a lane change under way
    weak_cue_mps: float = 0.3  # a slower drift counts only if MOBIL finds it plausible
    weak_cue_incentive_mps2: float = 1.0
    mobil_predict_mps2: float = 4.0  # MOBIL incentive that predicts a change with no cue
    require_lane_evidence: bool = True  # MOBIL only toward a lane seen in use
    lane_change_s: float = 4.0  # duration of a lane change (SUMO's default too)
    lane_change_delay_s: float = 0.5  # a predicted (not yet started) change begins after
    drift_tau_s: float = 0.25  # a small lateral drift fades within this when keeping lane
    turn_tau_s: float = 8.0  # an observed yaw rate decays within this
    turn_rise_gain: float = 1.0  # seconds a rising yaw rate keeps rising at its recent rate
    turn_total_deg: float = 90.0  # a junction turn, in all
    yield_ttc_s: float = 4.5  # urban: critical gap (s) a turning target needs
    committed_mps2: float = 0.5  # urban: accelerating this hard, the turn is committed
    # Fitted on real traffic (text/calibrate.py; docs/teacher_calibration.md):
    seen_change_max_s: float = math.inf  # a change seen longer ago than this predicts keep
    pred_decel_ratio: float = 0.8  # predicted speed ratio below this: decelerate ...
    pred_accel_ratio: float = 1.25  # ... above this: accelerate (the labels use 0.8/1.25)
    idm_accel_scale: float = 0.25  # x each type's IDM maximum acceleration
    idm_decel_scale: float = 1.5  # x each type's IDM comfortable deceleration
    idm_headway_scale: float = 1.0  # x each type's IDM desired time headway
    future_cv: bool = False  # Future: constant velocity (baselines.constant_velocity) ...
    cv_correction: float = 1.0  # ... plus this x IDM's deviation from constant speed
    # With map facts (option map=DIR; text/map_facts.py):
    map_lane_limits: bool = False  # no drift / MOBIL change toward a side the map has no lane
    merge_cue_mps: float = 0.3  # on a ramp, an auxiliary or an ending lane: a drift toward
    #                             the through lanes this fast is a lane change under way


DEFAULT_PARAMS = AnalyticParams()  # the defaults (the functions' default argument)


def params_from_dict(d: dict, base: AnalyticParams | None = None) -> AnalyticParams:
    """AnalyticParams from a dict of fields ("mobil" / "gaps" as dicts of their fields),
    over `base` (the defaults); unknown names are an error naming the valid ones."""
    base = base or AnalyticParams()
    names = {f.name for f in dataclasses.fields(AnalyticParams)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"unknown analytic teacher options {unknown}; choose from "
                         f"{sorted(names | {'params', 'map'})}")
    kw = dict(d)
    for key in ("mobil", "gaps"):
        if isinstance(kw.get(key), dict):
            kw[key] = dataclasses.replace(getattr(base, key), **kw[key])
    for k, v in kw.items():  # JSON has no infinity: null stands for it
        if v is None and isinstance(getattr(base, k), float):
            kw[k] = math.inf
    return dataclasses.replace(base, **kw)


def load_params(path) -> dict:
    """The fitted values of a calibration file (calibrate.py's JSON: its "params"), or a
    plain JSON object of AnalyticParams fields."""
    d = json.loads(Path(path).read_text())
    return d["params"] if isinstance(d, dict) and "params" in d else d
