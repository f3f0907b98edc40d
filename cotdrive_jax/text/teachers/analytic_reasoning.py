"""The analytic teacher's reasoning: every step's conclusions from the facts, no text.

`reason(facts, params, road_map)` -> `Reasoning` (the four-step dialogue's content);
`reason_direct(facts, params)` -> the one-pass answer of the no-CoT ablation. It reads
only `SceneFacts` (history), so its conclusions are checkable against the scene:

1. background: agents, counts, density, road;
2. interaction: the leader and IDM's acceleration behind it; every other agent's lane,
   gap, relative speed and drift (cut-ins); MOBIL's incentive and safety for the lanes to
   either side with gap acceptance (highway), or the conflict with crossing and oncoming
   agents with gap acceptance for turns (urban);
3. risk: TTC and THW thresholds (TTC < 3 s high, < 6 s medium; THW < 1 s high, < 2 s
   medium) and an urgency score per agent from type, proximity and TTC, combined over
   agents;
4. prediction: the lateral maneuver (observed lane change or lateral drift first: the
   strongest evidence; then MOBIL's verdict; urban: the turn a decaying yaw rate
   completes), the longitudinal one from the speed profile a relaxing acceleration
   (observed -> IDM) gives, classified by the labels' own rule (mean future over mean
   history speed: < 0.8 decelerate, > 1.25 accelerate), and future coordinates from that
   profile with a minimum-jerk lane change (highway) or CTRA with decaying turn rate
   (urban).

Same facts -> byte-identical answers. Parameters were tuned on the val splits of the
SUMO highway and urban windows (agreement.py measures the test splits).
"""


from __future__ import annotations

import dataclasses
import math

import numpy as np

from cotdrive_jax.text import driver_models as dm
from cotdrive_jax.text.dialogue import RISK_LEVELS
from cotdrive_jax.text.fact_types import NeighbourFacts, SceneFacts
from cotdrive_jax.text.facts import LANE_WIDTH_M
from cotdrive_jax.text.map_facts import MapFacts
from cotdrive_jax.text.teachers.analytic_lanes import (
    LaneOption,
    desired_speed,
    driver_idm,
    highway_lateral,
    idm_accel,
    lane_option,
    lead_gap_speed,
    nearest_neighbour,
)
from cotdrive_jax.text.teachers.analytic_params import DEFAULT_PARAMS, AnalyticParams

URGENCY_HIGH, URGENCY_MEDIUM = 0.85, 0.5  # combined urgency that alone makes risk high/medium


@dataclasses.dataclass(frozen=True)
class Reasoning:
    desired_speed: float
    leader: NeighbourFacts | None  # the agent the target follows (a cut-in counts)
    accel_idm: float
    options: tuple[LaneOption, ...]
    conflict: NeighbourFacts | None  # urban: the agent a turning target's path meets first
    conflict_s: float | None  # ... and when (s)
    yields: bool  # urban: that is sooner than the critical gap
    lateral: str
    lateral_why: str  # "lane change seen", "lateral drift", "slight drift, plausible",
    #                   "mobil", "turn", "none"
    turn_deg: float  # urban: predicted heading change over the horizon
    ratio: float  # predicted mean future / mean history speed
    mean_future_speed: float
    longitudinal: str
    future: tuple[tuple[int, float, float], ...]  # (s, x, y) at the horizons
    urgency: tuple[tuple[int, float], ...]  # (slot, urgency) highest first
    scene_urgency: float
    min_ttc: tuple[int, float] | None  # (slot, s)
    min_thw: tuple[int, float] | None
    risk: str
    chain_of_thought: bool = True  # False: reason_direct's one pass (the CoT ablation)
    road_map: MapFacts | None = None  # the map's facts (None: history-only teacher)


def _urban_leader(facts: SceneFacts) -> NeighbourFacts | None:
    best = None
    for n in facts.neighbours:
        if not n.in_path or n.relation != "ahead":
            continue
        if n.direction not in ("same direction", "stationary"):
            continue
        if best is None or n.gap < best.gap:
            best = n
    return best


def _turn_conflict(facts: SceneFacts, leader, path_x, path_y, dt: float):
    """The first agent whose constant-velocity path comes within a conflict radius of the
    target's predicted path, and when (s); (None, None) if nobody does. The target's path
    is the turning one, so a turn across oncoming traffic shows its conflict."""
    t = facts.target
    times = (np.arange(len(path_x)) + 1) * dt
    best, best_t = None, None
    for n in facts.neighbours:
        if n is leader or n.relation == "behind" or n.direction in ("stationary",
                                                                      "same direction"):
            continue  # parallel traffic turns with us; standing agents wait
        if t.type == "pedestrian" and n.type == "pedestrian":
            continue  # pedestrians pass each other; they do not wait for gaps
        nx, ny = n.x + n.vx * times, n.y + n.vy * times
        d = np.hypot(nx - path_x, ny - path_y)
        radius = (max(n.width, t.width) + min(n.length, t.length)) / 2 + 0.5
        hit = np.flatnonzero(d < radius)
        if len(hit) and (best_t is None or times[hit[0]] < best_t):
            best, best_t = n, float(times[hit[0]])
    return best, best_t


def _speed_ratio(mean_future: float, mean_hist: float, floor: float = 0.5) -> float:
    """The labels' rule (data/labels.py): a standing agent that stays standing keeps."""
    if mean_hist < floor and mean_future < floor:
        return 1.0
    return mean_future / max(mean_hist, floor)


def _classify_ratio(ratio: float, *, decel: float = 0.8, accel: float = 1.25) -> str:
    return "decelerate" if ratio < decel else "accelerate" if ratio > accel else "keep"


def reason(facts: SceneFacts, params: AnalyticParams = DEFAULT_PARAMS,
           road_map: MapFacts | None = None) -> Reasoning:
    """All four steps' conclusions from the facts (no text); `road_map`: the map's facts
    of the target (map-aware teacher), None for the history-only one."""
    p = params
    t = facts.target
    dt = 1.0 / facts.rate_hz
    horizon = max(facts.horizons_s)
    steps = int(round(horizon * facts.rate_hz))
    v0 = desired_speed(t.speed, t.accel_mean, p)
    highway = facts.road == "highway"

    # Car following: the same-lane leader, or a neighbour cutting in if it is nearer.
    if highway:
        leader = nearest_neighbour(facts.neighbours, lane=0, ahead=True)
        for n in facts.neighbours:  # (one still alongside is a risk, not yet a leader)
            if n.cut_in and n.relation == "ahead" and (leader is None or n.gap < leader.gap):
                leader = n
    else:
        leader = _urban_leader(facts)
    gap, v_lead = lead_gap_speed(leader)
    a_idm = idm_accel(t.type, t.speed, v0, gap, v_lead, p, a_lead=leader.accel if leader else 0.0)

    options: tuple[LaneOption, ...] = ()
    conflict, conflict_s, yields, turn_deg = None, None, False, 0.0
    if highway:
        options = tuple(lane_option(facts, s, v0, a_idm, leader, p) for s in ("left", "right"))
        lateral, why = highway_lateral(facts, options, p, road_map)
    else:
        turn_deg = _predicted_turn_deg(t, horizon, p)
        lateral, why = "keep", "none"
        if t.speed > 0.5 and abs(turn_deg) > 30.0:
            lateral, why = ("left" if turn_deg > 0 else "right"), "turn"

    # Longitudinal: roll IDM forward behind the leader the target will have.
    follow_gap, follow_v, follow_a = gap, v_lead, leader.accel if leader else 0.0
    if highway and lateral != "keep" and t.lane_change is None:
        opt = options[0] if lateral == "left" else options[1]
        follow_gap, follow_v = lead_gap_speed(opt.leader)
        follow_a = opt.leader.accel if opt.leader else 0.0
    a0 = float(np.clip(t.accel_mean, -8.0, 4.0))
    driver = driver_idm(t.type, t.speed, gap, p)

    def rollout(g, vl, al):
        return dm.idm_rollout(v=t.speed, a0=a0, v0=v0, gap=g, v_lead=vl, a_lead=al, dt=dt,
                              steps=steps, params=driver, tau_s=p.accel_tau_s)

    speeds, dist = rollout(follow_gap, follow_v, follow_a)
    if not highway and t.turn_cue is not None:
        # Gap acceptance for a turn: the turning target waits unless the conflicting
        # agent's arrival leaves at least the critical gap (signals handle straight on).
        px, py = dm.along_turn(dist, yaw_rate=math.radians(t.yaw_rate_deg_s),
                               yaw_tau_s=p.turn_tau_s, dt=dt)
        conflict, conflict_s = _turn_conflict(facts, leader, px, py, dt)
        # A target already accelerating into the turn has accepted its gap.
        yields = (conflict_s is not None and t.accel_mean < p.committed_mps2 and not bool(
            dm.accept_time_gap(time_gap_s=conflict_s, critical_s=p.yield_ttc_s)))
        if yields:  # a standing obstacle just short of where the paths meet
            k = int(round(conflict_s / dt)) - 1
            stop = max(float(dist[k]) - 2.0, 0.5)
            speeds, dist = rollout(min(follow_gap, stop), 0.0, 0.0)
    mean_future = float(np.mean(speeds))
    ratio = _speed_ratio(mean_future, t.speed_mean)
    longitudinal = _classify_ratio(ratio, decel=p.pred_decel_ratio, accel=p.pred_accel_ratio)

    future = _future(facts, lateral, dist, dt, steps, p, turn_deg)
    urg, scene_u, min_ttc, min_thw, risk = _risk(facts)
    return Reasoning(
        desired_speed=v0, leader=leader, accel_idm=a_idm, options=options, conflict=conflict,
        conflict_s=conflict_s, yields=yields, lateral=lateral, lateral_why=why, turn_deg=turn_deg,
        ratio=ratio, mean_future_speed=mean_future, longitudinal=longitudinal, future=future,
        urgency=urg, scene_urgency=scene_u, min_ttc=min_ttc, min_thw=min_thw, risk=risk,
        road_map=road_map if highway else None)


def reason_direct(facts: SceneFacts, params: AnalyticParams = DEFAULT_PARAMS) -> Reasoning:
    """The no-CoT answer: one pass over the target's own motion.

    It skips what the dialogue's steps spell out, which is what the paper's CoT ablation
    takes away: no interaction analysis (no IDM response to the leader, no MOBIL, no
    cut-ins, no gap acceptance) and no risk assessment beyond the nearest TTC. Lateral
    comes from the target's own cues, speed and turn rate are held at their current
    trend (constant acceleration, constant turn rate).
    """
    p = params
    t = facts.target
    dt = 1.0 / facts.rate_hz
    steps = int(round(max(facts.horizons_s) * facts.rate_hz))
    times = (np.arange(steps) + 1) * dt
    highway = facts.road == "highway"
    leader = nearest_neighbour(facts.neighbours, lane=0, ahead=True) if highway else None
    a0 = float(np.clip(t.accel_mean, -8.0, 4.0))
    speeds = np.maximum(t.speed + a0 * times, 0.0)
    dist = np.cumsum(0.5 * (np.concatenate([[t.speed], speeds[:-1]]) + speeds) * dt)
    turn_deg = 0.0
    if highway:
        lateral, why = "keep", "none"
        if t.lane_change is not None:
            lateral, why = t.lane_change, "lane change seen"
        elif abs(t.vx) >= p.lane_cue_mps:
            lateral, why = ("right" if t.vx > 0 else "left"), "lateral drift"
        x = t.vx * times
        y = dist
    else:
        turn_deg = t.yaw_rate_deg_s * max(facts.horizons_s)
        lateral, why = "keep", "none"
        if t.speed > 0.5 and abs(turn_deg) > 30.0:
            lateral, why = ("left" if turn_deg > 0 else "right"), "turn"
        x, y = dm.along_turn(dist, yaw_rate=math.radians(t.yaw_rate_deg_s),
                             yaw_tau_s=math.inf, dt=dt)
    future = _at_horizons(facts, x, y, dt)
    ratio = _speed_ratio(float(np.mean(speeds)), t.speed_mean)
    ttcs = [(n.slot, n.ttc) for n in facts.neighbours if n.ttc is not None]
    min_ttc = min(ttcs, key=lambda s: (s[1], s[0])) if ttcs else None
    level = dm.risk_from_thresholds(ttc_s=min_ttc[1] if min_ttc else math.inf,
                                    thw_s=math.inf)
    return Reasoning(
        desired_speed=t.speed, leader=leader, accel_idm=a0, options=(), conflict=None,
        conflict_s=None, yields=False, lateral=lateral, lateral_why=why, turn_deg=turn_deg,
        ratio=ratio, mean_future_speed=float(np.mean(speeds)),
        longitudinal=_classify_ratio(ratio), future=future, urgency=(), scene_urgency=0.0,
        min_ttc=min_ttc, min_thw=None, risk=RISK_LEVELS[level], chain_of_thought=False)


def _predicted_turn_deg(t, horizon: float, p: AnalyticParams) -> float:
    """Heading change (deg, CCW +) over the horizon: the yaw rate decays with turn_tau_s,
    and a junction turn ends after about turn_total_deg, less what is already turned."""
    tau = p.turn_tau_s
    yaw = t.yaw_rate_deg_s
    # A turn whose rate is still rising (the last second's rate above the history's mean)
    # is entering its arc: it keeps rising for about another second.
    mean = t.heading_change_deg / t.history_s if t.history_s > 0 else 0.0
    rise = yaw - mean
    if rise * yaw > 0:
        yaw += p.turn_rise_gain * math.copysign(min(abs(rise), 20.0), rise)
    ahead = yaw * tau * (1.0 - math.exp(-horizon / tau))
    done = t.heading_change_deg if t.heading_change_deg * ahead > 0 else 0.0
    left = max(p.turn_total_deg - abs(done), 0.0)
    return math.copysign(min(abs(ahead), left), ahead)


def _future(facts: SceneFacts, lateral: str, dist, dt, steps, p: AnalyticParams,
            turn_deg: float = 0.0) -> tuple[tuple[int, float, float], ...]:
    t = facts.target
    times = (np.arange(steps) + 1) * dt
    if facts.road == "highway":
        sign = -1.0 if lateral == "left" else 1.0
        if lateral != "keep" and t.vx * sign > 0.05:  # a lane change under way: finish it
            remaining = max(LANE_WIDTH_M - abs(t.lateral_shift), 0.3)
            remaining = min(remaining, abs(t.vx) * p.lane_change_s)
            duration = float(np.clip(2.0 * remaining / max(abs(t.vx), 0.1), 1.0,
                                     p.lane_change_s + 2.0))
            x = dm.min_jerk_lateral(times, distance=sign * remaining, duration=duration,
                                    v0=t.vx)
        elif lateral != "keep" and t.lane_change is None:  # predicted, not yet started
            x = dm.min_jerk_lateral(np.maximum(times - p.lane_change_delay_s, 0.0),
                                    distance=sign * LANE_WIDTH_M, duration=p.lane_change_s)
        else:  # keeping the lane (or settled after a change): a small drift fades
            vx = t.cv_vx if p.future_cv and t.cv_vx is not None else t.vx
            x = vx * p.drift_tau_s * (1.0 - np.exp(-times / p.drift_tau_s))
        y = np.asarray(dist)
        if p.future_cv and t.cv_vy is not None:
            # Constant velocity (evaluate's baseline rule, from the facts) plus the part
            # of IDM's profile that departs from holding the current speed.
            y = t.cv_vy * times + p.cv_correction * (y - t.speed * times)
    else:
        # The path turns by the predicted heading change (the one the maneuver is read
        # from), with the fading rate profile of along_turn: Future and Maneuver agree.
        tau, horizon = p.turn_tau_s, steps * dt
        yaw = math.radians(turn_deg) / (tau * (1.0 - math.exp(-horizon / tau)))
        x, y = dm.along_turn(dist, yaw_rate=yaw, yaw_tau_s=tau, dt=dt)
    return _at_horizons(facts, x, y, dt)


def _at_horizons(facts: SceneFacts, x, y, dt: float) -> tuple[tuple[int, float, float], ...]:
    """(s, x, y) of a path sampled at t = dt, 2 dt, ... at the task's horizons (0.1 m)."""
    out = []
    for h in facts.horizons_s:
        i = int(round(h / dt)) - 1
        out.append((int(h), round(float(x[i]), 1) + 0.0, round(float(y[i]), 1) + 0.0))
    return tuple(out)


def _risk(facts: SceneFacts):
    urg = []
    t = facts.target
    for n in facts.neighbours:
        # Approaching: the distance shrinks (relative position . relative velocity < 0).
        approaching = n.in_path or n.cut_in or (
            n.x * (n.vx - t.vx) + n.y * (n.vy - t.vy) < -0.1 * max(n.distance, 1.0))
        u = dm.urgency(type_weight=dm.pair_weight(t.type, n.type), distance_m=n.distance,
                       ttc_s=math.inf if n.ttc is None else n.ttc, approaching=approaching)
        urg.append((n.slot, round(float(u), 2)))
    urg.sort(key=lambda su: (-su[1], su[0]))
    scene_u = round(dm.scene_urgency([u for _, u in urg]), 2)
    ttcs = [(n.slot, n.ttc) for n in facts.neighbours if n.ttc is not None]
    thws = [(n.slot, n.thw) for n in facts.neighbours if n.thw is not None]
    min_ttc = min(ttcs, key=lambda s: (s[1], s[0])) if ttcs else None
    min_thw = min(thws, key=lambda s: (s[1], s[0])) if thws else None
    ttc = min_ttc[1] if min_ttc else math.inf
    thw = min_thw[1] if min_thw else math.inf
    level = dm.risk_from_thresholds(ttc_s=ttc, thw_s=thw)
    level = max(level, 2 if scene_u >= URGENCY_HIGH else 1 if scene_u >= URGENCY_MEDIUM else 0)
    return tuple(urg), scene_u, min_ttc, min_thw, RISK_LEVELS[level]
