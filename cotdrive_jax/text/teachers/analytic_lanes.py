"""The analytic teacher's car following and lane choice (highway): IDM, MOBIL, gaps.

`nearest_neighbour` finds the leader and followers per lane, `idm_accel` is IDM (+CAH)
behind a leader with the headway a driver shows it accepts (`driver_idm`), and
`lane_option` evaluates one adjacent lane with MOBIL (incentive, safety) and gap
acceptance. `highway_lateral` decides the lateral maneuver from them: an observed lane
change or lateral drift first (the strongest evidence), a slight drift only where MOBIL
finds it plausible, then MOBIL's verdict alone; with map facts, no change toward a side
without a lane and a slighter drift counts where the driver must merge.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cotdrive_jax.text import driver_models as dm
from cotdrive_jax.text.fact_types import NeighbourFacts, SceneFacts
from cotdrive_jax.text.facts import LANE_CUE_MPS
from cotdrive_jax.text.map_facts import MapFacts
from cotdrive_jax.text.teachers.analytic_params import AnalyticParams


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


def desired_speed(v: float, accel_mean: float, p: AnalyticParams) -> float:
    # A cruising agent is about at its desired speed; an accelerating one aims higher. (A
    # slowing one without a visible cause reacts to something unseen: no pull back up.)
    return max(v, 0.0) * (1.0 + p.desired_frac) + max(accel_mean, 0.0) * p.desired_accel_s


def driver_idm(type_name: str, v: float, gap: float, p: AnalyticParams) -> dm.IDMParams:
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


def idm_accel(type_name: str, v: float, v0: float, gap: float, v_lead: float,
         p: AnalyticParams, *, a_lead: float = 0.0, calibrate_gap: float | None = None
         ) -> float:
    """IDM (+CAH) acceleration (m/s^2) behind a leader `gap` m ahead at v_lead (gap inf:
    free road)."""
    params = driver_idm(type_name, v, gap if calibrate_gap is None else calibrate_gap, p)
    return dm.acc_scalar(v, v0, gap, v_lead, a_lead, params)


def lead_gap_speed(n: NeighbourFacts | None) -> tuple[float, float]:
    """(gap, speed) of a leader; an alongside one blocks (gap ~0); None is free road."""
    if n is None:
        return math.inf, 0.0
    return (0.1 if n.relation == "alongside" else n.gap), max(n.vy, 0.0)


def nearest_neighbour(neighbours, *, lane: int, ahead: bool) -> NeighbourFacts | None:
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


def lane_option(facts: SceneFacts, side: str, v0: float, a_now: float,
                 leader: NeighbourFacts | None, p: AnalyticParams) -> LaneOption:
    t = facts.target
    d = -1 if side == "left" else 1
    nb = facts.neighbours
    new_leader = nearest_neighbour(nb, lane=d, ahead=True)
    new_follower = nearest_neighbour(nb, lane=d, ahead=False)
    old_follower = nearest_neighbour(nb, lane=0, ahead=False)
    seen = (facts.lanes_left if side == "left" else facts.lanes_right) > 0
    lead_gap, lead_v = lead_gap_speed(new_leader)
    lag_gap = new_follower.gap if new_follower else math.inf
    cur_gap, _ = lead_gap_speed(leader)
    a_new = idm_accel(t.type, t.speed, v0, lead_gap, lead_v, p, calibrate_gap=cur_gap,
                 a_lead=new_leader.accel if new_leader else 0.0)
    # New follower: before it followed the new leader (or free road), after it follows us.
    nf_gain, nf_after = 0.0, 0.0
    if new_follower is not None:
        vf = max(new_follower.vy, 0.0)
        v0f = desired_speed(vf, new_follower.accel, p)
        if new_leader is not None:
            gap_before = (new_leader.y - new_follower.y
                          - (new_leader.length + new_follower.length) / 2)
            before = idm_accel(new_follower.type, vf, v0f, max(gap_before, 0.1), lead_v, p,
                          a_lead=new_leader.accel)
        else:
            before = idm_accel(new_follower.type, vf, v0f, math.inf, 0.0, p)
        nf_after = idm_accel(new_follower.type, vf, v0f, max(lag_gap, 0.1), t.speed, p,
                        a_lead=t.accel_mean, calibrate_gap=math.inf)  # its comfort headway
        nf_gain = nf_after - before
    # Old follower: before it followed us, after it follows our leader (or free road).
    of_gain = 0.0
    if old_follower is not None:
        vo = max(old_follower.vy, 0.0)
        v0o = desired_speed(vo, old_follower.accel, p)
        before = idm_accel(old_follower.type, vo, v0o, max(old_follower.gap, 0.1), t.speed, p,
                      a_lead=t.accel_mean)
        if leader is not None:
            gap_after = leader.y - old_follower.y - (leader.length + old_follower.length) / 2
            after = idm_accel(old_follower.type, vo, v0o, max(gap_after, 0.1), max(leader.vy, 0),
                         p, a_lead=leader.accel, calibrate_gap=old_follower.gap)
        else:
            after = idm_accel(old_follower.type, vo, v0o, math.inf, 0.0, p)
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


def highway_lateral(facts: SceneFacts, options, p: AnalyticParams,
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
