"""The analytic teacher: a deterministic reasoner that answers the four-step dialogue.

It reads only `SceneFacts` (history) and answers each step with numbers and the rule that
produced them, so its annotations are a real, checkable description of the scene:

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
import hashlib
import math
from collections.abc import Iterator, Sequence

import numpy as np

from cotdrive_jax.text import driver_models as dm
from cotdrive_jax.text.dialogue import (
    DIRECT,
    RISK_LEVELS,
    STEPS,
    DialogueResult,
    prompts,
    run_dialogue,
)
from cotdrive_jax.text.facts import (
    LANE_CUE_MPS,
    LANE_WIDTH_M,
    NeighbourFacts,
    SceneFacts,
    agent_name,
    count_text,
    traffic_level,
    type_text,
)
from cotdrive_jax.text.map_facts import (
    MapFacts,
    describe_map,
    load_map_index,
    map_disabled,
    windows_have_map,
)

VERSION = "6"  # bump when the reasoning or its wording changes (part of teacher.version)
URGENCY_HIGH, URGENCY_MEDIUM = 0.85, 0.5  # combined urgency that alone makes risk high/medium
MAX_LISTED = 6  # agents named in an answer's lists (most urgent first); the rest counted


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


@dataclasses.dataclass(frozen=True)
class LaneOption:
    """MOBIL's evaluation of one adjacent lane (highway)."""

    side: str  # "left" / "right"
    seen: bool  # a neighbour uses it, or the target came from it
    leader: NeighbourFacts | None
    follower: NeighbourFacts | None
    accel_new: float  # m/s^2, the target's IDM acceleration there
    follower_after: float  # m/s^2, the new follower's IDM acceleration after the change
    incentive: float  # m/s^2, MOBIL incentive incl. politeness and keep-right bias
    safe: bool
    gap_ok: bool
    lead_gap: float
    lag_gap: float

    @property
    def feasible(self) -> bool:
        return self.safe and self.gap_ok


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


def _desired_speed(v: float, accel_mean: float, p: AnalyticParams) -> float:
    # A cruising agent is about at its desired speed; an accelerating one aims higher. (A
    # slowing one without a visible cause reacts to something unseen: no pull back up.)
    return max(v, 0.0) * (1.0 + p.desired_frac) + max(accel_mean, 0.0) * p.desired_accel_s


def _driver(type_name: str, v: float, gap: float, p: AnalyticParams) -> dm.IDMParams:
    """The type's IDM parameters, with the time headway lowered to what the driver shows it
    accepts now (a driver steady at 1 s behind its leader is not about to brake)."""
    base = dm.TYPE_IDM[type_name]
    if (p.idm_accel_scale, p.idm_decel_scale, p.idm_headway_scale) != (1.0, 1.0, 1.0):
        base = dataclasses.replace(base, a_max=base.a_max * p.idm_accel_scale,
                                   b_comf=base.b_comf * p.idm_decel_scale,
                                   headway_s=base.headway_s * p.idm_headway_scale)
    if math.isfinite(gap) and v > 1.0:
        shown = (gap - base.s0) / v
        return dataclasses.replace(base, headway_s=float(np.clip(shown, p.min_headway_s,
                                                                 base.headway_s)))
    return base


def _idm(type_name: str, v: float, v0: float, gap: float, v_lead: float,
         p: AnalyticParams, *, a_lead: float = 0.0, calibrate_gap: float | None = None
         ) -> float:
    """IDM (+CAH) acceleration (m/s^2) behind a leader `gap` m ahead at v_lead (gap inf:
    free road)."""
    params = _driver(type_name, v, gap if calibrate_gap is None else calibrate_gap, p)
    return dm.acc_scalar(v, v0, gap, v_lead, a_lead, params)


def _lead(n: NeighbourFacts | None) -> tuple[float, float]:
    """(gap, speed) of a leader; an alongside one blocks (gap ~0); None is free road."""
    if n is None:
        return math.inf, 0.0
    return (0.1 if n.relation == "alongside" else n.gap), max(n.vy, 0.0)


def _nearest(neighbours, *, lane: int, ahead: bool) -> NeighbourFacts | None:
    """Nearest same-direction neighbour in lane `lane` ahead (or alongside) / behind."""
    best = None
    for n in neighbours:
        if n.lane_delta != lane or n.direction not in ("same direction", "stationary"):
            continue
        if ahead and n.relation == "alongside" and lane == 0:
            continue  # one of the two is mid lane change: not a car to follow
        if lane == 0 and n.drift <= -LANE_CUE_MPS:
            continue  # drifting out of the target's lane: leaving, not a car to follow
        if ahead and n.y < 0 and n.relation != "alongside":
            continue
        if not ahead and (n.y >= 0 or n.relation == "alongside"):
            continue
        if best is None or abs(n.y) < abs(best.y):
            best = n
    return best


def _lane_option(facts: SceneFacts, side: str, v0: float, a_now: float,
                 leader: NeighbourFacts | None, p: AnalyticParams) -> LaneOption:
    t = facts.target
    d = -1 if side == "left" else 1
    nb = facts.neighbours
    new_leader = _nearest(nb, lane=d, ahead=True)
    new_follower = _nearest(nb, lane=d, ahead=False)
    old_follower = _nearest(nb, lane=0, ahead=False)
    seen = (facts.lanes_left if side == "left" else facts.lanes_right) > 0
    lead_gap, lead_v = _lead(new_leader)
    lag_gap = new_follower.gap if new_follower else math.inf
    cur_gap, _ = _lead(leader)
    a_new = _idm(t.type, t.speed, v0, lead_gap, lead_v, p, calibrate_gap=cur_gap,
                 a_lead=new_leader.accel if new_leader else 0.0)
    # New follower: before it followed the new leader (or free road), after it follows us.
    nf_gain, nf_after = 0.0, 0.0
    if new_follower is not None:
        vf = max(new_follower.vy, 0.0)
        v0f = _desired_speed(vf, new_follower.accel, p)
        if new_leader is not None:
            gap_before = (new_leader.y - new_follower.y
                          - (new_leader.length + new_follower.length) / 2)
            before = _idm(new_follower.type, vf, v0f, max(gap_before, 0.1), lead_v, p,
                          a_lead=new_leader.accel)
        else:
            before = _idm(new_follower.type, vf, v0f, math.inf, 0.0, p)
        nf_after = _idm(new_follower.type, vf, v0f, max(lag_gap, 0.1), t.speed, p,
                        a_lead=t.accel_mean, calibrate_gap=math.inf)  # its comfort headway
        nf_gain = nf_after - before
    # Old follower: before it followed us, after it follows our leader (or free road).
    of_gain = 0.0
    if old_follower is not None:
        vo = max(old_follower.vy, 0.0)
        v0o = _desired_speed(vo, old_follower.accel, p)
        before = _idm(old_follower.type, vo, v0o, max(old_follower.gap, 0.1), t.speed, p,
                      a_lead=t.accel_mean)
        if leader is not None:
            gap_after = leader.y - old_follower.y - (leader.length + old_follower.length) / 2
            after = _idm(old_follower.type, vo, v0o, max(gap_after, 0.1), max(leader.vy, 0),
                         p, a_lead=leader.accel, calibrate_gap=old_follower.gap)
        else:
            after = _idm(old_follower.type, vo, v0o, math.inf, 0.0, p)
        of_gain = after - before
    incentive, safe, _ = dm.mobil(own_gain=a_new - a_now, new_follower_gain=nf_gain,
                                  old_follower_gain=of_gain, new_follower_accel=nf_after,
                                  to_right=side == "right", params=p.mobil)
    accepted, _, _ = dm.accept_gap(
        lead_gap=lead_gap, lag_gap=lag_gap, speed=t.speed,
        lead_closing=t.speed - lead_v if new_leader else 0.0,
        lag_closing=new_follower.vy - t.speed if new_follower else 0.0, params=p.gaps)
    return LaneOption(side=side, seen=seen, leader=new_leader, follower=new_follower,
                      accel_new=a_new, follower_after=nf_after, incentive=float(incentive),
                      safe=bool(safe), gap_ok=bool(accepted), lead_gap=lead_gap,
                      lag_gap=lag_gap)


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


def reason(facts: SceneFacts, params: AnalyticParams = AnalyticParams(),
           road_map: MapFacts | None = None) -> Reasoning:
    """All four steps' conclusions from the facts (no text); `road_map`: the map's facts
    of the target (map-aware teacher), None for the history-only one."""
    p = params
    t = facts.target
    dt = 1.0 / facts.rate_hz
    horizon = max(facts.horizons_s)
    steps = int(round(horizon * facts.rate_hz))
    v0 = _desired_speed(t.speed, t.accel_mean, p)
    highway = facts.road == "highway"

    # Car following: the same-lane leader, or a neighbour cutting in if it is nearer.
    if highway:
        leader = _nearest(facts.neighbours, lane=0, ahead=True)
        for n in facts.neighbours:  # (one still alongside is a risk, not yet a leader)
            if n.cut_in and n.relation == "ahead" and (leader is None or n.gap < leader.gap):
                leader = n
    else:
        leader = _urban_leader(facts)
    gap, v_lead = _lead(leader)
    a_idm = _idm(t.type, t.speed, v0, gap, v_lead, p, a_lead=leader.accel if leader else 0.0)

    options: tuple[LaneOption, ...] = ()
    conflict, conflict_s, yields, turn_deg = None, None, False, 0.0
    if highway:
        options = tuple(_lane_option(facts, s, v0, a_idm, leader, p) for s in ("left", "right"))
        lateral, why = _highway_lateral(facts, options, p, road_map)
    else:
        turn_deg = _predicted_turn_deg(t, horizon, p)
        lateral, why = "keep", "none"
        if t.speed > 0.5 and abs(turn_deg) > 30.0:
            lateral, why = ("left" if turn_deg > 0 else "right"), "turn"

    # Longitudinal: roll IDM forward behind the leader the target will have.
    follow_gap, follow_v, follow_a = gap, v_lead, leader.accel if leader else 0.0
    if highway and lateral != "keep" and t.lane_change is None:
        opt = options[0] if lateral == "left" else options[1]
        follow_gap, follow_v = _lead(opt.leader)
        follow_a = opt.leader.accel if opt.leader else 0.0
    a0 = float(np.clip(t.accel_mean, -8.0, 4.0))
    driver = _driver(t.type, t.speed, gap, p)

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


def reason_direct(facts: SceneFacts, params: AnalyticParams = AnalyticParams()) -> Reasoning:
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
    leader = _nearest(facts.neighbours, lane=0, ahead=True) if highway else None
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


def _highway_lateral(facts: SceneFacts, options, p: AnalyticParams,
                     road_map: MapFacts | None = None) -> tuple[str, str]:
    t = facts.target
    if t.lane_change is not None and (t.lane_change_ago_s is None
                                      or t.lane_change_ago_s <= p.seen_change_max_s):
        return t.lane_change, "lane change seen"
    side = "right" if t.vx > 0 else "left"
    if road_map is not None:
        # The map knows where lanes are: no change toward a side without one, and a
        # driver who must leave its lane (a ramp, an auxiliary or an ending lane) shows it
        # with a slighter drift toward the through lanes.
        room = {"left": road_map.lanes_left, "right": road_map.lanes_right}
        must = road_map.merge_side or ("left" if road_map.auxiliary and room["left"] else None)
        if must is not None and side == must and abs(t.vx) >= p.merge_cue_mps:
            return side, "merging"
        if p.map_lane_limits and room[side] == 0 and not road_map.on_ramp:
            options = tuple(o for o in options if room[o.side] > 0)
            if abs(t.vx) >= p.lane_cue_mps:
                return "keep", "no lane"
            side = None
        options = tuple(dataclasses.replace(o, seen=room[o.side] > 0) for o in options)
    if side is None:
        pass
    elif abs(t.vx) >= p.lane_cue_mps:
        return side, "lateral drift"
    if side is not None and abs(t.vx) >= p.weak_cue_mps:
        # A slight drift is a lane change only where MOBIL finds it plausible: a safe
        # change toward a lane in use with a positive incentive.
        o = next(o for o in options if o.side == side)
        if o.safe and o.incentive > p.weak_cue_incentive_mps2 and (o.seen or not
                                                                   p.require_lane_evidence):
            return side, "slight drift, plausible"
    best = None
    for o in options:
        if not o.feasible or (p.require_lane_evidence and not o.seen):
            continue
        if o.incentive > p.mobil_predict_mps2 and (best is None or o.incentive > best.incentive):
            best = o
    if best is not None:
        return best.side, "mobil"
    return "keep", "none"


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



# --- the answers' text -------------------------------------------------------------------


def _f(v: float, nd: int = 1) -> str:
    out = f"{v:.{nd}f}"
    return out[1:] if out.startswith("-") and float(out) == 0 else out


def _sg(v: float, nd: int = 2) -> str:
    out = f"{v:+.{nd}f}"
    return "+" + out[1:] if float(out) == 0 else out


def _name(n: NeighbourFacts | None) -> str:
    return "nobody" if n is None else agent_name(n)


def _plural(k: int, word: str) -> str:
    return f"{k} {word}{'' if k == 1 else 's'}"


def _counts(facts: SceneFacts) -> str:
    return ", ".join(count_text(k, name) for name, k in facts.type_counts.items())


def _place(facts: SceneFacts, n: NeighbourFacts) -> str:
    """Where an agent is: its lane on a highway; side and heading in a city."""
    if facts.road == "highway":
        return n.lane
    side = "left" if n.x < 0 else "right"
    return f"{n.relation} on the {side}, {n.direction}"


def _ranked(facts: SceneFacts, r: Reasoning) -> list[NeighbourFacts]:
    by_slot = {n.slot: n for n in facts.neighbours}
    return [by_slot[slot] for slot, _ in r.urgency]


def _background(facts: SceneFacts, r: Reasoning) -> str:
    t = facts.target
    lines = [f"- the target, {type_text(t.type)}: {_f(t.speed, 2)} m/s, heading "
             f"{_sg(t.heading_deg, 1)} deg, acceleration {_sg(t.accel_mean)} m/s^2, lateral "
             f"speed {_sg(t.vx)} m/s."]
    shown = facts.neighbours[:MAX_LISTED * 2]
    for n in shown:
        where = ("alongside" if n.relation == "alongside" else f"{_f(abs(n.y))} m {n.relation}")
        side = (f"{_f(abs(n.x))} m {'right' if n.x > 0 else 'left'}" if abs(n.x) >= 0.05
                else "centred")
        lines.append(f"- {agent_name(n)}: {n.lane}, {where}, {side}; {_f(n.speed, 2)} m/s, "
                     f"{n.direction}.")
    if len(facts.neighbours) > len(shown):
        lines.append(f"- and {len(facts.neighbours) - len(shown)} more, farther away.")
    if not facts.neighbours:
        lines.append(f"- no other road users within sensing range ({_f(facts.sensing_m, 0)} m).")
    nb = facts.neighbours
    if nb:
        mean = sum(n.speed for n in nb) / len(nb)
        stats = (f"{_plural(len(nb), 'other road user')} ({_counts(facts)}) within "
                 f"{_f(facts.sensing_m, 0)} m; density {_f(facts.density)} {facts.density_unit}"
                 f": {traffic_level(facts)} traffic. Their speeds {_f(min(n.speed for n in nb))}"
                 f"-{_f(max(n.speed for n in nb))} m/s, mean {_f(mean)}; the target is "
                 f"{_f(abs(t.speed - mean))} m/s {'faster' if t.speed >= mean else 'slower'}.")
    else:
        stats = (f"No other road users within {_f(facts.sensing_m, 0)} m; density "
                 f"{_f(facts.density)} {facts.density_unit}: the target drives alone.")
    if facts.road == "highway":
        lanes = (f"lane ids known, lanes in use: {facts.lanes_left} to the left and "
                 f"{facts.lanes_right} to the right of the target's" if facts.lane_known
                 else f"lanes inferred from {LANE_WIDTH_M} m lane widths")
        road = f"Highway, one direction of travel; {lanes}."
        if r.road_map is not None:
            road += f" Map (lanelet network): {describe_map(r.road_map)}."
    else:
        road = ("Urban road network with junctions; lanes unknown, so lanes and paths are "
                "judged from lateral offsets and headings.")
    return "[Agents]\n" + "\n".join(lines) + f"\n[Statistics]\n{stats}\n[Road]\n{road}"


def _leader_text(facts: SceneFacts, r: Reasoning) -> str:
    t = facts.target
    ld = r.leader
    if ld is None:
        where = "in the target's lane" if facts.road == "highway" else "in the target's path"
        return (f"No leader {where} within {_f(facts.sensing_m, 0)} m: free road. IDM gives "
                f"{_sg(r.accel_idm)} m/s^2 toward the desired {_f(r.desired_speed)} m/s.")
    how = "cutting in" if ld.cut_in else "in the target's lane" if facts.road == "highway" \
        else "in the target's path"
    dv = ld.vy - t.speed
    verdict = ("the leader constrains the target" if r.accel_idm < -0.3 else
               "a comfortable following distance" if r.accel_idm < 0.3 else
               "room to speed up")
    return (f"{agent_name(ld)} {how}, gap {_f(ld.gap)} m, {_f(abs(dv))} m/s "
            f"{'slower' if dv < 0 else 'faster'}. IDM (desired {_f(r.desired_speed)} m/s) gives "
            f"{_sg(r.accel_idm)} m/s^2: {verdict}.")


def _other_verdict(facts: SceneFacts, r: Reasoning, n: NeighbourFacts) -> str:
    if n.cut_in:
        return "cutting in, becomes the leader" if n is r.leader else "cutting in"
    if n is r.leader:
        return "the leader"
    if r.conflict is not None and n is r.conflict:
        return f"meets the target's path in {_f(r.conflict_s)} s"
    if n.ttc is not None and n.relation == "behind":
        return f"closing from behind, TTC {_f(n.ttc)} s"
    if n.ttc is not None:
        return f"on a collision course, TTC {_f(n.ttc)} s"
    adjacent = n.lane_delta in (-1, 1)
    if n.relation == "alongside":
        return "alongside: blocks a change to its side" if adjacent else "alongside, no conflict"
    if adjacent and n.closing > 0.5:
        return ("slower, the target passes it" if n.relation == "ahead"
                else "faster, coming up beside the target")
    if n.closing > 0.5:
        return ("closing, in another lane" if facts.road == "highway"
                else "approaching, paths do not meet")
    return "no conflict"


def _others_text(facts: SceneFacts, r: Reasoning) -> str:
    ranked = [n for n in _ranked(facts, r) if n is not r.leader or n.cut_in]
    if not ranked:
        return ("No other road users." if not facts.neighbours
                else "No other agent interacts with the target.")
    lines = []
    for n in ranked[:MAX_LISTED]:
        gap = "alongside" if n.relation == "alongside" else f"{_f(n.gap)} m {n.relation}"
        lines.append(f"- {agent_name(n)}, {_place(facts, n)}, {gap}, relative speed "
                     f"{_sg(n.rel_speed, 1)}"
                     f" m/s, drift {_sg(n.drift)} m/s: {_other_verdict(facts, r, n)}.")
    if len(ranked) > MAX_LISTED:
        lines.append(f"- {len(ranked) - MAX_LISTED} more with lower urgency: no conflict.")
    return "\n".join(lines)


def _option_text(o: LaneOption, p: AnalyticParams) -> str:
    if not o.seen and p.require_lane_evidence:
        return f"{o.side} lane: none seen in use, not considered"
    follower = (f"new follower {_sg(o.follower_after, 1)} m/s^2" if o.follower is not None
                else "no new follower")
    safety = ("safe" if o.safe else "unsafe") + f" ({follower})"
    gaps = (f"gaps lead {_f(o.lead_gap) if math.isfinite(o.lead_gap) else 'open'} / lag "
            f"{_f(o.lag_gap) if math.isfinite(o.lag_gap) else 'open'} m "
            f"{'accepted' if o.gap_ok else 'too short'}")
    return f"MOBIL {o.side}: incentive {_sg(o.incentive)} m/s^2, {safety}, {gaps}"


def _intent_text(facts: SceneFacts, r: Reasoning, p: AnalyticParams) -> str:
    t = facts.target
    if facts.road == "highway":
        if t.lane_change and t.lane_change_ago_s is not None:
            seen = f"changed to the {t.lane_change} lane {_f(t.lane_change_ago_s)} s ago"
        elif t.lane_change:  # lane ids unknown: inferred from the shift, time unknown
            seen = (f"moved {_sg(t.lateral_shift)} m, more than half a lane: a change to "
                    f"the {t.lane_change} lane (lane ids unknown, its time unknown)")
        else:
            seen = "no lane change in the history"
        head = f"History: {seen}; lateral speed {_sg(t.vx)} m/s (+ right)."
        return head + " " + "; ".join(_option_text(o, p) for o in r.options) + "."
    turn = (f"turning {t.turn_cue}" if t.turn_cue else "no turn under way")
    head = (f"History: yaw rate {_sg(t.yaw_rate_deg_s, 1)} deg/s, heading change "
            f"{_sg(t.heading_change_deg, 1)} deg: {turn}.")
    if t.turn_cue is None:
        return head + " No gap is needed for a turn."
    if r.conflict is None:
        return head + " Gap acceptance: no agent meets the target's turning path."
    committed = "is committed" if t.accel_mean >= p.committed_mps2 else "may go"
    verdict = (f"below the critical {_f(p.yield_ttc_s)} s: the target must yield" if r.yields
               else f"the target {committed}")
    return (head + f" Gap acceptance: {agent_name(r.conflict)} meets the turning path in "
            f"{_f(r.conflict_s)} s, {verdict}.")


def _interaction(facts: SceneFacts, r: Reasoning, p: AnalyticParams) -> str:
    return (f"[Leader]\n{_leader_text(facts, r)}\n[Others]\n{_others_text(facts, r)}\n"
            f"[Intent]\n{_intent_text(facts, r, p)}")


def _risk_why(facts: SceneFacts, r: Reasoning) -> str:
    ttc = r.min_ttc[1] if r.min_ttc else math.inf
    thw = r.min_thw[1] if r.min_thw else math.inf
    u = r.scene_urgency
    rules = {"high": [(ttc < 3, f"TTC {_f(ttc)} s < 3 s"), (thw < 1, f"THW {_f(thw, 2)} s < 1 s"),
                      (u >= URGENCY_HIGH, f"urgency {_f(u, 2)} >= {URGENCY_HIGH}")],
             "medium": [(ttc < 6, f"TTC {_f(ttc)} s < 6 s"), (thw < 2, f"THW {_f(thw, 2)} s < 2 s"),
                        (u >= URGENCY_MEDIUM, f"urgency {_f(u, 2)} >= {URGENCY_MEDIUM}")]}
    if r.risk in rules:
        return " and ".join(text for hit, text in rules[r.risk] if hit)
    return (f"no TTC below 6 s, no THW below 2 s, urgency {_f(u, 2)} < {URGENCY_MEDIUM}")


def _risk_answer(facts: SceneFacts, r: Reasoning) -> str:
    by_slot = {n.slot: n for n in facts.neighbours}
    parts = []
    if r.min_ttc:
        n = by_slot[r.min_ttc[0]]
        parts.append(f"Minimum TTC {_f(r.min_ttc[1])} s with {agent_name(n)} (closing "
                     f"{_f(max(n.closing, 0.0))} m/s at {_f(n.gap)} m).")
    else:
        parts.append("No agent is closing in the target's path: no finite TTC.")
    if r.min_thw:
        n = by_slot[r.min_thw[0]]
        who = "the target behind it" if n.relation == "ahead" else f"{agent_name(n)} behind"
        parts.append(f"Minimum THW {_f(r.min_thw[1], 2)} s ({who}).")
    else:
        parts.append("No car-following headway in the target's path.")
    top = [(by_slot[s], u) for s, u in r.urgency[:MAX_LISTED]]
    if top:
        urg = (", ".join(f"{agent_name(n)} {_f(u, 2)}" for n, u in top)
               + f"; combined over {_plural(len(r.urgency), 'agent')}: {_f(r.scene_urgency, 2)}.")
    else:
        urg = "No agents: urgency 0.00."
    return (f"[Collision]\n{' '.join(parts)}\n[Urgency]\n{urg}\n[Level]\n"
            f"{r.risk}: {_risk_why(facts, r)}.")


def _lateral_why(facts: SceneFacts, r: Reasoning, p: AnalyticParams) -> str:
    t = facts.target
    if r.lateral_why == "lane change seen" and t.lane_change_ago_s is not None:
        return (f"{r.lateral}: the target changed to the {t.lane_change} lane "
                f"{_f(t.lane_change_ago_s)} s ago, within the 4 s window")
    if r.lateral_why == "lane change seen":  # lane ids unknown: its time is unknown too
        return (f"{r.lateral}: the target moved {_sg(t.lateral_shift)} m over its "
                f"{_f(t.history_s)} s history, more than half a lane: a change to the "
                f"{t.lane_change} lane (lane ids unknown)"
                f"{', within the 4 s window' if t.history_s <= 4.0 else ''}")
    if r.lateral_why in ("lateral drift", "slight drift, plausible"):
        strength = "" if r.lateral_why == "lateral drift" else " (slight, and MOBIL finds it safe)"
        return (f"{r.lateral}: lateral speed {_sg(t.vx)} m/s toward the {r.lateral} "
                f"lane{strength}, a lane change under way")
    if r.lateral_why == "merging" and r.road_map is not None:
        m = r.road_map
        need = ("it is on an on-ramp" if m.on_ramp else "its lane ends ahead"
                if m.lane_ends_m is not None else "its lane is an auxiliary lane")
        return (f"{r.lateral}: {need} (map), and its lateral speed {_sg(t.vx)} m/s toward "
                f"the {r.lateral} shows the merge under way")
    if r.lateral_why == "no lane":
        return (f"keep: lateral speed {_sg(t.vx)} m/s, but the map has no lane to the "
                f"{'right' if t.vx > 0 else 'left'} of the target's: drift within the lane")
    if r.lateral_why == "mobil":
        o = r.options[0] if r.lateral == "left" else r.options[1]
        return (f"{r.lateral}: no drift yet, but MOBIL's incentive {_sg(o.incentive)} m/s^2 "
                f"is strong and the change safe")
    if r.lateral_why == "turn":
        return (f"{r.lateral}: the yaw rate {_sg(t.yaw_rate_deg_s, 1)} deg/s, fading, turns "
                f"the target {_sg(r.turn_deg, 0)} deg over {max(facts.horizons_s)} s (> 30)")
    if facts.road == "highway":
        return (f"keep: lateral speed {_sg(t.vx)} m/s, no lane change seen, and no lane "
                f"offers a strong enough safe incentive")
    return (f"keep: the yaw rate {_sg(t.yaw_rate_deg_s, 1)} deg/s turns the target only "
            f"{_sg(r.turn_deg, 0)} deg over {max(facts.horizons_s)} s (within 30)")


def _longitudinal_why(facts: SceneFacts, r: Reasoning) -> str:
    t = facts.target
    behind = (f"behind {agent_name(r.leader)}" if r.leader is not None else "on a free road")
    if r.yields:
        behind = f"yielding to {agent_name(r.conflict)}"
    rule = ("< 0.8" if r.longitudinal == "decelerate" else "> 1.25"
            if r.longitudinal == "accelerate" else "within 0.8-1.25")
    return (f"{r.longitudinal}: IDM {behind}, starting from the observed "
            f"{_sg(t.accel_mean)} m/s^2, gives a mean speed of {_f(r.mean_future_speed)} m/s "
            f"over {max(facts.horizons_s)} s against {_f(t.speed_mean)} m/s in the history: "
            f"ratio {_f(r.ratio, 2)} {rule}")


def _motion_text(facts: SceneFacts, r: Reasoning) -> str:
    if facts.road == "highway":
        lat = ("a minimum-jerk lane change of up to 3.5 m" if r.lateral != "keep" and
               facts.target.lane_change is None else "the lateral drift fading")
        return f"IDM speed profile along the lane, with {lat}"
    return "IDM speed profile along a path whose turn rate fades (CTRA)"


def annotation_text(facts: SceneFacts, r: Reasoning) -> str:
    """The final annotation (fixed layout of dialogue.ANNOTATION_FIELDS)."""
    t = facts.target
    if facts.neighbours:
        who = (f"{_plural(len(facts.neighbours), 'other road user')} ({_counts(facts)}) within "
               f"{_f(facts.sensing_m, 0)} m")
    else:
        who = f"no other road users within {_f(facts.sensing_m, 0)} m"
    scene = (f"{facts.road}, {who}, {traffic_level(facts)} traffic ({_f(facts.density)} "
             f"{facts.density_unit}); target {type_text(t.type)} at {_f(t.speed)} m/s, "
             f"{_sg(t.accel_mean, 1)} m/s^2.")
    if r.road_map is not None:
        scene += f" Map: {describe_map(r.road_map)}."
    if r.leader is not None:
        inter = (f"follows {agent_name(r.leader)}{' (cutting in)' if r.leader.cut_in else ''} "
                 f"at {_f(r.leader.gap)} m, {_sg(r.leader.vy - t.speed, 1)} m/s")
    else:
        inter = "free road ahead"
    extra = [n for n in _ranked(facts, r) if n is not r.leader][:2]
    if r.yields:
        inter += f"; yields to {agent_name(r.conflict)} ({_f(r.conflict_s)} s)"
    for n in extra:
        inter += f"; {agent_name(n)} {_place(facts, n)}: {_other_verdict(facts, r, n)}"
    risk_bits = [f"TTC {_f(r.min_ttc[1])} s ({_name_slot(facts, r.min_ttc[0])})"
                 if r.min_ttc else "no closing TTC"]
    if r.chain_of_thought:  # headway and urgency are the risk step's assessment
        risk_bits += [f"THW {_f(r.min_thw[1], 2)} s" if r.min_thw else "no headway constraint",
                      f"urgency {_f(r.scene_urgency, 2)}"]
    future = "; ".join(f"{h}s ({_f(x)}, {_f(y)})" for h, x, y in r.future)
    what = {"keep": "keeps its lane" if facts.road == "highway" else "goes straight",
            "left": "changes to the left lane" if facts.road == "highway" else "turns left",
            "right": "changes to the right lane" if facts.road == "highway" else "turns right"}
    speed = {"keep": "holds its speed", "decelerate": "slows down", "accelerate": "speeds up"}
    if r.yields:
        because = f"yielding to {agent_name(r.conflict)}"
    elif r.leader is not None:
        because = f"behind {agent_name(r.leader)}"
    else:
        because = "on a free road"
    summary = (f"The target {what[r.lateral]} and {speed[r.longitudinal]} {because} "
               f"(speed ratio {_f(r.ratio, 2)}); risk is {r.risk}.")
    return "\n".join((f"Scene: {scene}", f"Interaction: {inter}.",
                      f"Risk: {r.risk}; {', '.join(risk_bits)}.",
                      f"Maneuver: lateral={r.lateral}, longitudinal={r.longitudinal}",
                      f"Future: {future}", f"Summary: {summary}"))


def _name_slot(facts: SceneFacts, slot: int) -> str:
    return next(agent_name(n) for n in facts.neighbours if n.slot == slot)


def answers(facts: SceneFacts, r: Reasoning, p: AnalyticParams = AnalyticParams()
            ) -> dict[str, str]:
    """The four steps' answers and the direct (no-CoT) one, keyed as dialogue's steps."""
    annotation = annotation_text(facts, r)
    prediction = (f"[Reasoning]\nLateral: {_lateral_why(facts, r, p)}.\nLongitudinal: "
                  f"{_longitudinal_why(facts, r)}.\nFuture: {_motion_text(facts, r)}.\n"
                  f"[Annotation]\n{annotation}")
    return {"background": _background(facts, r), "interaction": _interaction(facts, r, p),
            "risk": _risk_answer(facts, r), "prediction": prediction, DIRECT: annotation}


# --- the teacher -------------------------------------------------------------------------


class _Scripted:
    """A ChatBackend that replies to user turn k with the k-th prepared answer."""

    def __init__(self, name: str, version: str, replies: dict[str, str], cot: bool):
        self.name, self.version = name, version
        self._order = [replies[s] for s in (STEPS if cot else (DIRECT,))]

    def chat(self, messages, *, validate=None) -> str:
        k = sum(m["role"] == "user" for m in messages) - 1
        answer = self._order[k]
        if validate is not None:
            validate(answer)  # a template drift is a bug here: fail loudly, never re-ask
        return answer


class AnalyticTeacher:
    """Teacher protocol: deterministic, offline, fast; `params` tune the reasoner."""

    name = "analytic"

    def __init__(self, params: AnalyticParams | None = None, *, map_dir=None):
        self.params = params or AnalyticParams()
        self.map_index = load_map_index(map_dir) if map_dir else None
        # The parameters are part of the version: other options, other annotations.
        digest = hashlib.sha256(repr(dataclasses.asdict(self.params)).encode()).hexdigest()
        self.version = (f"analytic-{VERSION}+{prompts().version}+params:{digest[:8]}"
                        + ("+map" if self.map_index else ""))

    def road_map(self, facts: SceneFacts) -> MapFacts | None:
        return self.map_index.for_facts(facts) if self.map_index else None

    def annotate(self, facts: SceneFacts, *, cot: bool = True) -> DialogueResult:
        r = (reason(facts, self.params, self.road_map(facts)) if cot
             else reason_direct(facts, self.params))
        backend = _Scripted(self.name, self.version, answers(facts, r, self.params), cot)
        return run_dialogue(backend, facts, cot=cot)

    def annotate_many(self, facts: Sequence[SceneFacts], *, cot: bool = True
                      ) -> Iterator[tuple[int, DialogueResult]]:
        # CPU-bound pure Python: threads would only contend for the GIL; in input order.
        for i, f in enumerate(facts):
            yield i, self.annotate(f, cot=cot)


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
    import json
    from pathlib import Path

    d = json.loads(Path(path).read_text())
    return d["params"] if isinstance(d, dict) and "params" in d else d


def make_analytic_teacher(**options) -> AnalyticTeacher:
    """get_teacher("analytic", **options): options are AnalyticParams fields, plus
    `params=FILE` (a calibration JSON, applied first; fields given beside it win) and
    `map=DIR` (the prepared windows folder: map facts from its lanelet networks;
    absent / False (also the string "False"): the history-only teacher). build_dataset
    and agreement add `map=` their --windows folder by default (`with_default_map`)."""
    params_file = options.pop("params", None)
    map_dir = options.pop("map", None)
    fields = load_params(params_file) if params_file else {}
    fields.update(options)
    return AnalyticTeacher(params_from_dict(fields),
                           map_dir=None if map_disabled(map_dir) else map_dir)


def with_default_map(teacher_name: str, options: dict, windows) -> dict:
    """The analytic teacher's options with `map=<windows>` added where none is given and
    the windows came from a source with a lanelet network (CommonRoad; meta.json
    `source`): map context on by default where there is a map. `map=False` keeps the
    history-only teacher; other teachers and map-less sources (highD, SUMO, NGSIM csv,
    ApolloScape) are left as they are."""
    if teacher_name != "analytic" or "map" in options or not windows_have_map(windows):
        return dict(options)
    from pathlib import Path

    return {**options, "map": str(Path(windows).resolve())}
