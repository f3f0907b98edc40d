"""Scene facts: what a teacher may know about one window, from its history only.

`scene_facts(window, task)` reads ONE window (the fields of tasks.window_schema without
the windows axis) and returns a `SceneFacts`: the target's kinematics and intent cues, and
per neighbour its type, lane relation, gap, relative speed, TTC, time headway and lateral
drift toward the target's lane. The future (`fut`, `fut_valid`) and the labels (`lat`,
`lon`) are never read: facts are what a driver could see at t0.

Frame (data/windows.py): the target's frame at t0, origin at the target, +y forward, +x
right, metres; headings in radians CCW from the target's forward (+y) in urban windows and
from the road's direction in highway windows (the same axis there, to within the target's
own heading). `lane_offset` counts lanes to the right of the target's lane at t0.

Masks are obeyed: an invalid agent or step is never read as data. A NaN in a valid
entry is an error naming the field, feature, agent and step; an agent type code outside
tracks.AgentType is an error naming the code (AgentType.UNKNOWN is a type of its own,
reasoned about as a vehicle of unknown kind).

Missing values are facts too, and the text says so rather than printing a number: no lane
ids (`lane_known` False, or the target's own lane unknown at t0) -> lanes inferred from
LANE_WIDTH_M geometry and a lane change inferred from the lateral shift, with no time
(`lane_change_ago_s` None); an unknown type -> "of unknown type"; an unknown size (0 in
agent_size) -> DEFAULT_SIZE, flagged `size_known=False` ("size unknown, taken as ...");
a target history shorter than VELOCITY_WINDOW_S -> rates over what there is, and the text
names that span; no neighbours -> "none".

`SceneFacts.to_dict()` / `SceneFacts.from_dict()` round-trip through JSON. Floats are
rounded (2 decimals; 3 for accelerations and rates) so their text renders identically
wherever they are computed. The dataclasses are in text/fact_types.py, their text
(`describe`) in text/facts_text.py.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from cotdrive_jax.baselines import constant_velocity
from cotdrive_jax.data.tasks import FEATURES, TaskSpec, window_schema
from cotdrive_jax.data.tracks import AgentType
from cotdrive_jax.text.driver_models import closest_approach
from cotdrive_jax.text.fact_types import NeighbourFacts, SceneFacts, TargetFacts

LANE_WIDTH_M = 3.5  # assumed lane width where lanes must be inferred from geometry
VELOCITY_WINDOW_S = 1.0  # velocities and trends from the last ~1 s of history
HIGHWAY_DENSITY_HALF_M = 50.0  # highway density: agents within +-50 m, per 100 m of road
URBAN_DENSITY_RADIUS_M = 30.0  # urban density: agents within 30 m
LANE_CUE_MPS = 0.2  # lateral speed beyond which a lane change is under way (cue)
TURN_CUE_DEG_S = 4.0  # yaw rate beyond which a turn is under way (cue)
CUT_IN_DRIFT_MPS = 0.25  # lateral speed toward the target's lane that marks a cut-in
CUT_IN_RANGE_M = 40.0  # ... for a neighbour at most this far ahead (bumper gap)
STATIONARY_MPS = 0.5
TTC_MAX_S = 15.0  # a longer time to collision says nothing about risk: reported as none

# Length, width (m) for agents whose size the source does not give (0 in agent_size).
DEFAULT_SIZE = {"car": (4.5, 1.8), "truck": (12.0, 2.5), "bus": (12.0, 2.55),
                "motorcycle": (2.2, 0.8), "bicycle": (1.8, 0.6), "pedestrian": (0.5, 0.5),
                "unknown": (4.5, 1.8)}
VEHICLE_TYPES = ("car", "truck", "bus", "unknown", "motorcycle")

_X, _Y, _HEAD, _SPEED, _ACC, _LANE = (FEATURES.index(f) for f in
                                      ("x", "y", "heading", "speed", "accel", "lane_offset"))


# --- building facts ----------------------------------------------------------------------

_FIELDS = ("hist", "hist_valid", "lane_valid", "agent_valid", "agent_type", "agent_size",
           "lane_known")


def facts_from_split(arrays: Mapping[str, np.ndarray], task: TaskSpec,
                     indices: Sequence[int] | np.ndarray) -> list[SceneFacts]:
    """Facts of windows `indices` of a split (dict of arrays with the windows axis)."""
    keys = [k for k in window_schema(task) if k in arrays]
    out = []
    for i in indices:
        try:
            out.append(scene_facts({k: arrays[k][int(i)] for k in keys}, task))
        except ValueError as e:
            where = f"window {int(i)}"
            if all(k in arrays for k in ("recording", "agent_id", "frame")):
                where += (f" (recording {int(arrays['recording'][i])}, agent "
                          f"{int(arrays['agent_id'][i])}, frame {int(arrays['frame'][i])})")
            raise ValueError(f"{where}: {e}") from e
    return out


def scene_facts(window: Mapping[str, np.ndarray], task: TaskSpec) -> SceneFacts:
    """Facts of one window (tasks.window_schema fields without the windows axis)."""
    _check_window(window, task)
    dt = task.dt
    hist = np.asarray(window["hist"], np.float64)
    hv = np.asarray(window["hist_valid"], bool)
    lv = np.asarray(window["lane_valid"], bool)
    av = np.asarray(window["agent_valid"], bool)
    types = np.asarray(window["agent_type"])
    sizes = np.asarray(window["agent_size"], np.float64)
    # Lane offsets count lanes from the target's lane at t0: without it (lane_valid False
    # there) no offset means anything, whatever the source's flag says.
    lane_known = bool(window["lane_known"]) and bool(lv[0, -1])
    highway = bool(task.highway)
    if not av[0]:
        raise ValueError("window field 'agent_valid': the target (agent 0) is not valid")
    for a in np.flatnonzero(av):
        _check_agent(int(a), hist, hv, sizes, types)

    target = _target_facts(hist[0], hv[0], lv[0], _type_name(types[0]), sizes[0], dt,
                           lane_known=lane_known, highway=highway)
    neighbours = tuple(
        _neighbour_facts(int(a), hist[a], hv[a], lv[a], _type_name(types[a]), sizes[a],
                         target, dt, lane_known=lane_known, highway=highway)
        for a in np.flatnonzero(av) if a > 0)

    deltas = [n.lane_delta for n in neighbours if n.lane_delta is not None
              and n.direction == "same direction"]
    # A lane the target came from exists: moving right means there is one to the left.
    came_from_left = int(target.lane_change == "right")
    came_from_right = int(target.lane_change == "left")
    lanes_left = max([came_from_left] + [-d for d in deltas if d < 0])
    lanes_right = max([came_from_right] + [d for d in deltas if d > 0])
    if highway:
        near = sum(abs(n.y) <= HIGHWAY_DENSITY_HALF_M for n in neighbours) + 1
        density, unit = near * 100.0 / (2 * HIGHWAY_DENSITY_HALF_M), "agents per 100 m"
    else:
        density = float(sum(n.distance <= URBAN_DENSITY_RADIUS_M for n in neighbours))
        unit = f"agents within {URBAN_DENSITY_RADIUS_M:.0f} m"
    fut_s = task.fut_steps * dt
    horizons = tuple(range(1, int(math.floor(fut_s + 1e-9)) + 1)) or (1,)
    return SceneFacts(
        task=task.name, road="highway" if highway else "urban", rate_hz=float(task.rate_hz),
        history_s=_r((task.hist_steps - 1) * dt), sensing_m=_r(task.neighbour_radius_m),
        horizons_s=horizons,
        lane_known=lane_known, lanes_left=int(lanes_left), lanes_right=int(lanes_right),
        density=_r(density), density_unit=unit, target=target, neighbours=neighbours,
        recording=_int_field(window, "recording"), agent_id=_int_field(window, "agent_id"),
        frame=_int_field(window, "frame"))


def _check_window(window: Mapping[str, np.ndarray], task: TaskSpec) -> None:
    schema = window_schema(task)
    missing = [k for k in _FIELDS if k not in window]
    if missing:
        raise ValueError(f"window is missing fields {missing} (expected tasks.window_schema "
                         f"fields of one window)")
    for k in _FIELDS:
        shape = np.shape(window[k])
        if shape != schema[k][0]:
            raise ValueError(f"window field {k!r} has shape {shape}, expected {schema[k][0]} "
                             f"for task {task.name!r} (one window, no leading batch axis)")


def _check_agent(a: int, hist, hv, sizes, types) -> None:
    who = "the target (agent 0)" if a == 0 else f"agent {a}"
    if not hv[a, -1]:
        raise ValueError(f"window field 'hist_valid': {who} is marked valid in agent_valid "
                         f"but has no valid state at t0 (last history step)")
    steps = np.flatnonzero(hv[a])
    block = hist[a, steps]
    bad = ~np.isfinite(block)
    if bad.any():
        s, f = np.argwhere(bad)[0]
        raise ValueError(f"window field 'hist': feature {FEATURES[f]!r} of {who} at history "
                         f"step {int(steps[s])} is {block[s, f]} in a valid entry")
    if not np.isfinite(sizes[a]).all():
        raise ValueError(f"window field 'agent_size': {who} has size {sizes[a].tolist()}")
    code = int(types[a])
    if code not in AgentType._value2member_map_:
        raise ValueError(f"window field 'agent_type': {who} has type code {code}, not one of "
                         f"tracks.AgentType {[(t.value, t.name) for t in AgentType]}")


def _type_name(code) -> str:
    return AgentType(int(code)).name.lower()


def _int_field(window: Mapping[str, np.ndarray], key: str) -> int:
    return int(window[key]) if key in window else -1


def _r(v: float, nd: int = 2) -> float:
    out = round(float(v), nd)
    return 0.0 if out == 0 else out  # no "-0.0" in the text


def _run_start(valid: np.ndarray) -> int:
    """First index of the contiguous run of valid steps ending at t0 (the last step)."""
    invalid = np.flatnonzero(~valid)
    return int(invalid[-1]) + 1 if len(invalid) else 0


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _kinematics(h: np.ndarray, valid: np.ndarray, dt: float) -> dict[str, float]:
    """Velocity (target frame), yaw rate and history span of one agent from its positions."""
    last = len(valid) - 1
    start = _run_start(valid)
    k = max(1, int(round(VELOCITY_WINDOW_S / dt)))
    j = max(start, last - k)
    if j < last:
        span = (last - j) * dt
        vx = (h[last, _X] - h[j, _X]) / span
        vy = (h[last, _Y] - h[j, _Y]) / span
        yaw = _wrap(h[last, _HEAD] - h[j, _HEAD]) / span
        acc = float(np.mean(h[j:last + 1, _ACC]))
    else:  # a single point: the velocity its speed and heading imply
        vx = -h[last, _SPEED] * math.sin(h[last, _HEAD])
        vy = h[last, _SPEED] * math.cos(h[last, _HEAD])
        yaw, acc = 0.0, float(h[last, _ACC])
    return {"vx": float(vx), "vy": float(vy), "yaw": float(yaw), "acc_mean": acc,
            "start": start, "history_s": (last - start) * dt}


def _size(type_name: str, size: np.ndarray) -> tuple[float, float, bool]:
    """(length, width, known): the DEFAULT_SIZE of the type where the source gives none."""
    length, width = float(size[0]), float(size[1])
    dl, dw = DEFAULT_SIZE[type_name]
    return (length if length > 0 else dl), (width if width > 0 else dw), bool(
        length > 0 and width > 0)


def _target_facts(h, valid, lane_valid, type_name, size, dt, *, lane_known: bool,
                  highway: bool) -> TargetFacts:
    kin = _kinematics(h, valid, dt)
    last, start = len(valid) - 1, kin["start"]
    speeds = h[valid, _SPEED]
    length, width, size_known = _size(type_name, size)
    lane_change, ago = None, None
    lanes = np.flatnonzero(lane_valid)
    if lane_known and len(lanes):
        off = np.round(h[lanes, _LANE]).astype(int)
        moved = np.flatnonzero(off != 0)
        if len(moved):
            i = moved[-1]
            # An earlier offset < 0 means the target was in a lane to its left: it moved
            # right (offsets count lanes to the right of its lane at t0).
            lane_change = "right" if off[i] < 0 else "left"
            ago = (last - lanes[i]) * dt
    shift = h[last, _X] - h[start, _X]
    if lane_change is None and highway and not lane_known and abs(shift) > LANE_WIDTH_M / 2:
        # Lanes unknown: more than half a lane moved is a change, at a time unknown.
        lane_change = "right" if shift > 0 else "left"
    vx, yaw_deg = kin["vx"], math.degrees(kin["yaw"])
    # One step of evaluate's constant-velocity baseline from t0 (the target is at the
    # origin at t0), divided by dt: the very velocity the baseline extrapolates.
    cv = constant_velocity(hist=h[None], hist_valid=np.asarray(valid, bool)[None],
                           fut_steps=1, dt=dt)[0, 0].astype(np.float64) - h[last, :2]
    lane_cue = None
    if highway and abs(vx) >= LANE_CUE_MPS:
        lane_cue = "right" if vx > 0 else "left"
    turn_cue = None
    if not highway and abs(yaw_deg) >= TURN_CUE_DEG_S and h[last, _SPEED] > STATIONARY_MPS:
        turn_cue = "left" if yaw_deg > 0 else "right"
    return TargetFacts(
        slot=0, type=type_name, x=0.0, y=0.0, speed=_r(h[last, _SPEED]),
        accel=_r(h[last, _ACC], 3), heading_deg=_r(math.degrees(h[last, _HEAD])),
        vx=_r(vx), vy=_r(kin["vy"]), length=_r(length), width=_r(width), lane_delta=0,
        history_s=_r(kin["history_s"]), size_known=size_known, speed_mean=_r(speeds.mean()),
        speed_min=_r(speeds.min()), speed_max=_r(speeds.max()),
        accel_mean=_r(kin["acc_mean"], 3), lateral_shift=_r(shift),
        yaw_rate_deg_s=_r(yaw_deg, 3),
        heading_change_deg=_r(math.degrees(_wrap(h[last, _HEAD] - h[start, _HEAD]))),
        lane_change=lane_change, lane_change_ago_s=None if ago is None else _r(ago),
        lane_cue=lane_cue, turn_cue=turn_cue, cv_vx=_r(cv[0] / dt, 3), cv_vy=_r(cv[1] / dt, 3))


def _direction(heading_deg: float, speed: float) -> str:
    if speed < STATIONARY_MPS:
        return "stationary"
    a = abs(heading_deg)
    if a <= 30:
        return "same direction"
    if a >= 150:
        return "oncoming"
    return "crossing leftward" if heading_deg > 0 else "crossing rightward"


def _lane_name(delta: int | None) -> str:
    if delta is None:
        return "unknown lane"
    if delta == 0:
        return "same lane"
    side = "right" if delta > 0 else "left"
    return f"{side} lane" if abs(delta) == 1 else f"{abs(delta)} lanes {side}"


def _neighbour_facts(slot, h, valid, lane_valid, type_name, size, target: TargetFacts, dt,
                     *, lane_known: bool, highway: bool) -> NeighbourFacts:
    kin = _kinematics(h, valid, dt)
    last = len(valid) - 1
    x, y = float(h[last, _X]), float(h[last, _Y])
    speed = float(h[last, _SPEED])
    heading_deg = math.degrees(_wrap(h[last, _HEAD]))
    length, width, size_known = _size(type_name, size)
    relative_deg = math.degrees(_wrap(math.radians(heading_deg - target.heading_deg)))
    direction = _direction(heading_deg if not highway else relative_deg, speed)
    vehicle_like = type_name != "pedestrian"
    if lane_known and lane_valid[last]:
        lane_delta: int | None = int(round(h[last, _LANE]))
    elif highway or (vehicle_like and direction in ("same direction", "stationary")):
        lane_delta = int(round(x / LANE_WIDTH_M))  # geometry: lanes of LANE_WIDTH_M
    else:
        lane_delta = None
    gap = abs(y) - (length + target.length) / 2
    if gap <= 0:
        relation, gap = "alongside", 0.0
    else:
        relation = "ahead" if y > 0 else "behind"
    vx, vy = kin["vx"], kin["vy"]
    # Relative speed from both agents' speeds at t0 (the position-difference vy lags by
    # about half the velocity window: it would bias TTC for a braking leader).
    rel_speed = (speed * math.cos(_wrap(h[last, _HEAD]))
                 - target.speed * math.cos(math.radians(target.heading_deg)))
    closing = {"ahead": -rel_speed, "behind": rel_speed}.get(relation, 0.0)
    side = 1.0 if x > 0 else -1.0 if x < 0 else 0.0
    drift = -side * vx  # its own lateral speed toward the target's lane (not relative)
    if highway:
        in_path = lane_delta == 0
    else:
        in_path = abs(x) < (width + target.width) / 2 + 0.5
    cut_in = (lane_delta is not None and abs(lane_delta) == 1 and relation != "behind"
              and gap <= CUT_IN_RANGE_M and drift >= CUT_IN_DRIFT_MPS and vehicle_like)
    ttc = thw = None
    if (in_path or cut_in) and relation != "alongside":
        if closing > 0.1 and gap / closing <= TTC_MAX_S:
            ttc = gap / closing
        follower_speed = target.speed if relation == "ahead" else max(vy, 0.0)
        if follower_speed > STATIONARY_MPS:
            thw = gap / follower_speed
    elif cut_in:
        # Alongside with bumpers overlapping: the conflict is sideways, so the time is the
        # one until the lateral clearance between the two bodies closes.
        clearance = max(abs(x) - (width + target.width) / 2, 0.0)
        lateral_closing = -side * (vx - target.vx)
        if lateral_closing > 0.1 and clearance / lateral_closing <= TTC_MAX_S:
            ttc = clearance / lateral_closing
    elif not highway:  # crossing or oncoming paths: time to a close approach
        ttc = _crossing_ttc(x, y, vx - target.vx, vy - target.vy, width, length, target)
    return NeighbourFacts(
        slot=slot, type=type_name, x=_r(x), y=_r(y), speed=_r(speed), accel=_r(h[last, _ACC], 3),
        heading_deg=_r(heading_deg), vx=_r(vx), vy=_r(vy), length=_r(length), width=_r(width),
        lane_delta=lane_delta, history_s=_r(kin["history_s"]), size_known=size_known,
        distance=_r(math.hypot(x, y)), relation=relation, lane=_lane_name(lane_delta),
        direction=direction, gap=_r(gap), rel_speed=_r(rel_speed), closing=_r(closing),
        in_path=bool(in_path), ttc=None if ttc is None else _r(ttc),
        thw=None if thw is None else _r(thw), drift=_r(drift), cut_in=bool(cut_in))


def _crossing_ttc(x, y, rvx, rvy, width, length, target: TargetFacts) -> float | None:
    """Urban, outside the target's path: time to the closest approach when the two would
    come within a conflict radius (their half sizes plus 1 m) moving as now."""
    t, d = closest_approach(rel_pos=np.array([x, y]), rel_vel=np.array([rvx, rvy]))
    radius = (max(width, length) + max(target.width, target.length)) / 2 * 0.6 + 1.0
    if float(t) > 0.05 and float(d) < radius:
        return float(t)
    return None
