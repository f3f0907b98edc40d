"""Textbook driver models the analytic teacher reasons with: pure numpy, vectorised.

Units throughout: metres (m), seconds (s), m/s, m/s^2, radians unless a name says _deg.
Gaps are bumper-to-bumper (m); an absent leader is an infinite gap. Every function takes
arrays or scalars and broadcasts; none keeps state.

- IDM (Treiber, Hennecke, Helbing 2000): car-following acceleration; with the
  constant-acceleration heuristic (Kesting, Treiber, Helbing 2010, "ACC model") so that a
  closing leader far enough away does not cause IDM's unrealistically hard braking.
- MOBIL (Kesting, Treiber, Helbing 2007): lane-change incentive and safety from IDM
  accelerations of the changer and the followers it affects.
- Gap acceptance: a lane change or merge needs a lead and a lag gap above critical values
  that grow with speed and closing speed; a turn across a stream needs a time gap above a
  critical gap (HCM-style values).
- TTC, time headway, closest approach (for crossing paths).
- Urgency score per agent from type, proximity and TTC, combined over agents so the count
  of close agents raises it.
- Motion models for the future: an IDM rollout behind a moving leader (the acceleration
  relaxing from the observed one), a minimum-jerk lateral lane-change profile, and a
  turn-rate-and-acceleration path (CTRA with a turn rate that decays).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

_EPS = 1e-6


@dataclasses.dataclass(frozen=True)
class IDMParams:
    """IDM parameters; defaults are Treiber's highway values (car)."""

    a_max: float = 1.4  # m/s^2, maximum acceleration
    b_comf: float = 2.0  # m/s^2, comfortable deceleration
    headway_s: float = 1.4  # s, desired time headway T
    s0: float = 2.0  # m, jam distance
    delta: float = 4.0  # free-road exponent


def idm_acceleration(*, v, v0, gap=np.inf, dv=0.0, params: IDMParams = IDMParams()):
    """IDM acceleration (m/s^2).

    v: own speed (m/s); v0: desired speed (m/s, > 0); gap: bumper-to-bumper distance to the
    leader (m, inf = free road); dv: approach rate v - v_leader (m/s, > 0 closing).
    """
    v = np.asarray(v, np.float64)
    v0 = np.maximum(np.asarray(v0, np.float64), 0.1)
    gap = np.asarray(gap, np.float64)
    dv = np.asarray(dv, np.float64)
    p = params
    free = 1.0 - (np.maximum(v, 0.0) / v0) ** p.delta
    s_star = p.s0 + np.maximum(0.0, v * p.headway_s + v * dv / (2.0 * np.sqrt(p.a_max * p.b_comf)))
    finite = np.isfinite(gap)
    safe_gap = np.where(finite, np.maximum(gap, 0.1), 1.0)
    interaction = np.where(finite, (s_star / safe_gap) ** 2, 0.0)
    return p.a_max * (free - interaction)


# Per-type IDM parameters (our choice, from typical values: heavy vehicles accelerate and
# brake less; cyclists and pedestrians move gently and keep short gaps).
TYPE_IDM = {
    "car": IDMParams(), "unknown": IDMParams(),
    "truck": IDMParams(a_max=0.8, b_comf=1.5, headway_s=1.7, s0=3.0),
    "bus": IDMParams(a_max=0.9, b_comf=1.5, headway_s=1.7, s0=3.0),
    "motorcycle": IDMParams(a_max=2.0, b_comf=2.5, headway_s=1.2, s0=1.5),
    "bicycle": IDMParams(a_max=0.8, b_comf=1.5, headway_s=1.0, s0=1.5),
    "pedestrian": IDMParams(a_max=0.5, b_comf=1.0, headway_s=0.8, s0=0.8),
}


def _idm_scalar(v: float, v0: float, gap: float, dv: float, p: IDMParams) -> float:
    free = 1.0 - (max(v, 0.0) / max(v0, 0.1)) ** p.delta
    if not math.isfinite(gap):
        return p.a_max * free
    s_star = p.s0 + max(0.0, v * p.headway_s + v * dv / (2.0 * math.sqrt(p.a_max * p.b_comf)))
    return p.a_max * (free - (s_star / max(gap, 0.1)) ** 2)


def _cah_scalar(v: float, gap: float, v_lead: float, a_lead: float, a_max: float) -> float:
    """Constant-acceleration heuristic: the acceleration that just avoids a collision if
    the leader keeps its acceleration (Kesting, Treiber, Helbing 2010)."""
    a_l = min(a_lead, a_max)
    gap = max(gap, 0.1)
    if v_lead * (v - v_lead) <= -2.0 * gap * a_l:
        denom = v_lead ** 2 - 2.0 * gap * a_l
        return v * v * a_l / denom if denom > 1e-6 else a_l
    return a_l - (max(v - v_lead, 0.0) ** 2) / (2.0 * gap)


def acc_scalar(v: float, v0: float, gap: float, v_lead: float, a_lead: float,
               p: IDMParams, coolness: float = 0.99) -> float:
    """IDM with the constant-acceleration heuristic (Treiber and Kesting's ACC model): as
    IDM, except that where IDM would brake harder than the situation needs (a closing
    leader still far enough away) the braking is blended toward CAH's, as real drivers
    do. Bounded below by -3 b_comf - the hardest braking the model asks for."""
    a_idm = _idm_scalar(v, v0, gap, v - v_lead, p)
    if not math.isfinite(gap):
        return a_idm
    a_cah = _cah_scalar(v, gap, v_lead, a_lead, p.a_max)
    if a_idm >= a_cah:
        return a_idm
    a = (1.0 - coolness) * a_idm + coolness * (
        a_cah + p.b_comf * math.tanh((a_idm - a_cah) / p.b_comf))
    return max(a, -3.0 * p.b_comf - 3.0)


def acc_acceleration(*, v, v0, gap=np.inf, v_lead=0.0, a_lead=0.0,
                     params: IDMParams = IDMParams()):
    """Vectorised acc_scalar (m/s^2): v own speed, v0 desired speed, gap bumper to bumper
    (m, inf = free road), v_lead / a_lead the leader's speed and acceleration."""
    f = np.vectorize(lambda *a: acc_scalar(*a, params), otypes=[np.float64])
    return f(v, v0, gap, v_lead, a_lead)


def idm_rollout(*, v: float, a0: float, v0: float, gap: float = math.inf,
                v_lead: float = 0.0, a_lead: float = 0.0, dt: float, steps: int,
                params: IDMParams = IDMParams(), tau_s: float = 2.0,
                a_min: float = -8.0):
    """Speeds (m/s) and travelled distances (m) at t = dt .. steps*dt of a driver following
    a leader under IDM (with the constant-acceleration heuristic: acc_scalar).

    The driver's acceleration blends from the observed a0 to IDM's with weight
    exp(-t / tau_s) (drivers do not jump to a model's value); the leader starts `gap` m
    ahead (bumper to bumper; inf = free road) at v_lead with an acceleration a_lead that
    fades with the same time constant, and never reverses. Where the model needs harder
    braking than b_comf, it overrides the blend; the driver never closes to less than
    0.5 m. Speeds floor at 0 and accelerations at a_min. Sub-steps of dt/4.
    """
    sub = 4
    h = dt / sub
    speeds, dists = np.empty(steps), np.empty(steps)
    x = 0.0
    t = 0.0
    for i in range(steps * sub):
        w = math.exp(-(t + 0.5 * h) / max(tau_s, 1e-6))
        a_model = acc_scalar(v, v0, gap, v_lead, a_lead * w, params)
        a = w * a0 + (1.0 - w) * a_model
        if a_model < min(a, -params.b_comf):
            a = a_model  # braking harder than comfortable is a need, not a habit: no blend
        a = max(a, a_min)
        v_next = max(v + a * h, 0.0)
        vl_next = max(v_lead + a_lead * w * h, 0.0)
        step = 0.5 * (v + v_next) * h
        if math.isfinite(gap):
            lead_step = 0.5 * (v_lead + vl_next) * h
            if gap + lead_step - step < 0.5:  # never drive into the leader
                step = max(gap + lead_step - 0.5, 0.0)
                v_next = min(v_next, vl_next)
            gap += lead_step - step
        x += step
        v, v_lead, t = v_next, vl_next, t + h
        if (i + 1) % sub == 0:
            speeds[(i + 1) // sub - 1], dists[(i + 1) // sub - 1] = v, x
    return speeds, dists


@dataclasses.dataclass(frozen=True)
class MobilParams:
    politeness: float = 0.3  # weight of the followers' accelerations in the incentive
    threshold: float = 0.2  # m/s^2 an advantage must exceed (avoids ping-pong)
    b_safe: float = 4.0  # m/s^2 the new follower may at most be forced to brake
    keep_right_bias: float = 0.2  # m/s^2 added toward the right lane (keep-right rule)


def mobil(*, own_gain, new_follower_gain, old_follower_gain, new_follower_accel,
          to_right, params: MobilParams = MobilParams()):
    """MOBIL decision for one candidate lane.

    own_gain = a_self(new lane) - a_self(now); new_follower_gain = a_new_follower(after) -
    a_new_follower(before) (<= 0 typically); old_follower_gain likewise for the follower
    left behind; new_follower_accel = its acceleration after the change (safety);
    to_right: bool, the candidate lane lies to the right (gets the keep-right bias).
    Returns (incentive m/s^2, safe bool, change bool).
    """
    p = params
    bias = np.where(np.asarray(to_right), p.keep_right_bias, -p.keep_right_bias)
    incentive = (np.asarray(own_gain, np.float64)
                 + p.politeness * (np.asarray(new_follower_gain) + np.asarray(old_follower_gain))
                 + bias)
    safe = np.asarray(new_follower_accel) >= -p.b_safe
    return incentive, safe, safe & (incentive > p.threshold)


@dataclasses.dataclass(frozen=True)
class GapParams:
    """Critical gaps of a lane change / merge (m) and of a turn across a stream (s)."""

    lead_min_m: float = 2.0  # fixed part of the critical lead gap
    lead_s: float = 0.5  # + this many seconds of the closing speed toward the new leader
    lag_min_m: float = 3.0
    lag_s: float = 0.6  # + this many seconds of own speed ...
    lag_closing_s: float = 1.5  # + this many seconds of the lag vehicle's closing speed
    turn_critical_s: float = 4.5  # critical time gap to cross or join a stream (HCM ~4-7)


def accept_gap(*, lead_gap, lag_gap, speed, lead_closing=0.0, lag_closing=0.0,
               params: GapParams = GapParams()):
    """Gap acceptance for a lane change or merge; returns (accepted, lead_ok, lag_ok).

    lead_gap / lag_gap: gaps (m) to the new leader and new follower (inf = none);
    speed: own speed (m/s); lead_closing: own speed - new leader's (m/s, > 0 closing);
    lag_closing: new follower's speed - own (m/s, > 0 it closes in).
    """
    p = params
    lead_crit = p.lead_min_m + p.lead_s * np.maximum(np.asarray(lead_closing, np.float64), 0.0)
    lag_crit = (p.lag_min_m + p.lag_s * np.maximum(np.asarray(speed, np.float64), 0.0)
                + p.lag_closing_s * np.maximum(np.asarray(lag_closing, np.float64), 0.0))
    lead_ok = np.asarray(lead_gap) >= lead_crit
    lag_ok = np.asarray(lag_gap) >= lag_crit
    return lead_ok & lag_ok, lead_ok, lag_ok


def accept_time_gap(*, time_gap_s, critical_s: float = GapParams.turn_critical_s):
    """A turn or crossing is accepted when the conflicting agent arrives later than the
    critical gap (s); inf (nobody conflicting) is always accepted."""
    return np.asarray(time_gap_s, np.float64) >= critical_s


def time_to_collision(*, gap, closing_speed):
    """TTC (s) = gap / closing speed while closing (> 0.1 m/s), else inf. gap in m."""
    gap = np.maximum(np.asarray(gap, np.float64), 0.0)
    closing = np.asarray(closing_speed, np.float64)
    return np.where(closing > 0.1, gap / np.maximum(closing, _EPS), np.inf)


def time_headway(*, gap, speed):
    """THW (s) = gap / follower's speed; inf when the follower (nearly) stands (< 0.5)."""
    speed = np.asarray(speed, np.float64)
    return np.where(speed > 0.5, np.maximum(np.asarray(gap, np.float64), 0.0)
                    / np.maximum(speed, _EPS), np.inf)


def closest_approach(*, rel_pos, rel_vel, horizon_s: float = 8.0):
    """Time (s, in [0, horizon]) and distance (m) of closest approach of two agents moving
    at constant velocity; rel_pos, rel_vel (..., 2) of the other agent relative to self."""
    p = np.asarray(rel_pos, np.float64)
    v = np.asarray(rel_vel, np.float64)
    vv = (v * v).sum(-1)
    t = np.where(vv > _EPS, -(p * v).sum(-1) / np.maximum(vv, _EPS), 0.0)
    t = np.clip(t, 0.0, horizon_s)
    d = np.linalg.norm(p + v * t[..., None], axis=-1)
    return t, d


# Vulnerability weight per agent type (tracks.AgentType names): a pedestrian or cyclist
# is hurt most and moves least predictably; heavy vehicles need the longest to stop.
TYPE_WEIGHT = {"pedestrian": 1.0, "bicycle": 0.9, "motorcycle": 0.8, "truck": 0.7,
               "bus": 0.7, "car": 0.55, "unknown": 0.6}


_UNPOWERED = ("pedestrian", "bicycle")


def pair_weight(target_type: str, other_type: str) -> float:
    """TYPE_WEIGHT of the other agent, x 0.3 when neither agent is powered (pedestrians
    and cyclists rarely hurt each other)."""
    w = TYPE_WEIGHT[other_type]
    return w * 0.3 if target_type in _UNPOWERED and other_type in _UNPOWERED else w


def urgency(*, type_weight, distance_m, ttc_s, approaching=True, proximity_m: float = 20.0,
            ttc_scale_s: float = 3.0, passive: float = 0.3):
    """Per-agent urgency in [0, 1]: type weight x max(proximity term, TTC term).

    proximity term exp(-distance / proximity_m), scaled by `passive` for an agent that is
    not approaching (moving away, or standing off the target's path); TTC term
    exp(-ttc / ttc_scale_s) (0 when not closing: ttc inf).
    """
    prox = np.exp(-np.maximum(np.asarray(distance_m, np.float64), 0.0) / proximity_m)
    prox = prox * np.where(np.asarray(approaching), 1.0, passive)
    ttc = np.asarray(ttc_s, np.float64)
    ttc_term = np.where(np.isfinite(ttc), np.exp(-np.maximum(ttc, 0.0) / ttc_scale_s), 0.0)
    return np.clip(np.asarray(type_weight, np.float64) * np.maximum(prox, ttc_term), 0.0, 1.0)


def scene_urgency(agent_urgency) -> float:
    """Combine per-agent urgencies as a probabilistic OR, 1 - prod(1 - u): one very urgent
    agent dominates, and many moderately urgent ones add up (the count matters)."""
    u = np.clip(np.asarray(agent_urgency, np.float64), 0.0, 1.0)
    return float(1.0 - np.prod(1.0 - u)) if u.size else 0.0


def risk_from_thresholds(*, ttc_s, thw_s, ttc_high: float = 3.0, ttc_medium: float = 6.0,
                         thw_high: float = 1.0, thw_medium: float = 2.0) -> int:
    """0 low / 1 medium / 2 high from the smallest TTC and THW (s; inf = none)."""
    ttc, thw = float(ttc_s), float(thw_s)
    if ttc < ttc_high or thw < thw_high:
        return 2
    if ttc < ttc_medium or thw < thw_medium:
        return 1
    return 0


# --- motion models for the future ------------------------------------------------------


def min_jerk_lateral(t, *, distance: float, duration: float, v0: float = 0.0):
    """Lateral offset (m) at times t (s) of a minimum-jerk move over `distance` (m, signed)
    in `duration` (s) that starts with lateral speed v0 (m/s) and zero acceleration and
    ends at rest; constant after `duration`."""
    t = np.asarray(t, np.float64)
    T = max(duration, _EPS)
    # x(t) = c1 t + c3 t^3 + c4 t^4 + c5 t^5 with x(0)=0, x'(0)=v0, x''(0)=0 and
    # x(T)=D, x'(T)=0, x''(T)=0: the three end conditions give c3..c5 linearly.
    m = np.array([[T ** 3, T ** 4, T ** 5],
                  [3 * T ** 2, 4 * T ** 3, 5 * T ** 4],
                  [6 * T, 12 * T ** 2, 20 * T ** 3]])
    c3, c4, c5 = np.linalg.solve(m, [distance - v0 * T, -v0, 0.0])
    tc = np.minimum(t, T)
    return v0 * tc + c3 * tc ** 3 + c4 * tc ** 4 + c5 * tc ** 5


def along_turn(dists, *, yaw_rate: float, yaw_tau_s: float, dt: float):
    """(x, y) arrays in the agent's frame (+y forward, +x right) after travelling `dists`
    (m, cumulative, at t = dt, 2 dt, ...) along a path whose turn rate (rad/s, CCW +)
    decays as yaw_rate * exp(-t / yaw_tau_s): with the IDM speed profile this is CTRA
    whose turn ends, as turns at junctions do (inf keeps the rate constant)."""
    d = np.asarray(dists, np.float64)
    t_mid = (np.arange(len(d)) + 0.5) * dt
    if np.isfinite(yaw_tau_s):
        heading = yaw_rate * yaw_tau_s * (1.0 - np.exp(-t_mid / yaw_tau_s))
    else:
        heading = yaw_rate * t_mid
    step = np.diff(d, prepend=0.0)
    return np.cumsum(-step * np.sin(heading)), np.cumsum(step * np.cos(heading))
