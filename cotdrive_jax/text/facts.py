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
wherever they are computed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from cotdrive_jax.baselines import constant_velocity
from cotdrive_jax.data.tasks import FEATURES, TaskSpec, window_schema
from cotdrive_jax.data.tracks import AgentType
from cotdrive_jax.text.driver_models import closest_approach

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


@dataclasses.dataclass(frozen=True)
class AgentFacts:
    """One agent at t0, in the target frame (m, m/s, m/s^2, degrees)."""

    slot: int  # 0 = target, k = neighbour slot k of the window (nearest first)
    type: str  # AgentType name, lower case
    x: float  # m, + right of the target
    y: float  # m, + ahead of the target
    speed: float
    accel: float
    heading_deg: float  # CCW from the target's forward
    vx: float  # m/s, velocity from the last ~1 s of positions (+ right)
    vy: float  # m/s (+ forward)
    length: float  # m; DEFAULT_SIZE of its type where the source gives none
    width: float
    lane_delta: int | None  # lanes right of the target's lane (- left); None unknown
    history_s: float  # seconds of contiguous history up to t0
    # False: length or width not given (0 in agent_size); the DEFAULT_SIZE is used.
    size_known: bool = dataclasses.field(default=True, kw_only=True)


@dataclasses.dataclass(frozen=True)
class TargetFacts(AgentFacts):
    speed_mean: float  # m/s over the valid history
    speed_min: float
    speed_max: float
    accel_mean: float  # m/s^2 over the last ~1 s
    lateral_shift: float  # m moved right over the contiguous history
    yaw_rate_deg_s: float  # over the last ~1 s, CCW + (left)
    heading_change_deg: float  # over the contiguous history, CCW +
    lane_change: str | None  # "left"/"right": the lane id changed during the history
    lane_change_ago_s: float | None  # seconds since that change; None: unknown (a change
    #                                  inferred from the lateral shift, lane ids unknown)
    lane_cue: str | None  # "left"/"right": lateral speed beyond LANE_CUE_MPS
    turn_cue: str | None  # "left"/"right": yaw rate beyond TURN_CUE_DEG_S
    # The constant-velocity baseline's velocity (baselines.constant_velocity: the last two
    # valid history points), m/s, target frame; None in facts written before it existed.
    cv_vx: float | None = dataclasses.field(default=None, kw_only=True)
    cv_vy: float | None = dataclasses.field(default=None, kw_only=True)


@dataclasses.dataclass(frozen=True)
class NeighbourFacts(AgentFacts):
    distance: float  # m, centre to centre
    relation: str  # "ahead" / "behind" / "alongside" (bumpers overlap)
    lane: str  # "same lane", "left lane", "2 lanes right", "unknown lane", ...
    direction: str  # "same direction", "oncoming", "crossing leftward", ... "stationary"
    gap: float  # m, longitudinal bumper-to-bumper gap (0 alongside)
    rel_speed: float  # m/s, its forward speed minus the target's
    closing: float  # m/s, rate the gap shrinks (> 0 closing)
    in_path: bool  # in the target's lane / path
    ttc: float | None  # s, only when closing in the path (or cutting in); None otherwise
    thw: float | None  # s, time headway of the follower of the pair, when in the path
    drift: float  # m/s lateral speed toward the target's lane centre (+ toward)
    cut_in: bool  # adjacent lane, ahead or alongside, drifting into the target's lane


@dataclasses.dataclass(frozen=True)
class SceneFacts:
    task: str
    road: str  # "highway" / "urban"
    rate_hz: float
    history_s: float  # task history span (s), t0 included
    sensing_m: float  # neighbours farther than this at t0 are not in the window
    horizons_s: tuple[int, ...]  # whole seconds of the future the prediction covers
    lane_known: bool  # lane ids given by the source and the target's lane known at t0
    #                   (else lanes are inferred from geometry)
    lanes_left: int  # lanes seen to the target's left (from neighbours or its own history)
    lanes_right: int
    density: float
    density_unit: str
    target: TargetFacts
    neighbours: tuple[NeighbourFacts, ...]  # nearest first
    recording: int = -1
    agent_id: int = -1
    frame: int = -1

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["horizons_s"] = list(self.horizons_s)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SceneFacts:
        kw = dict(d)
        kw["horizons_s"] = tuple(kw["horizons_s"])
        kw["target"] = TargetFacts(**kw["target"])
        kw["neighbours"] = tuple(NeighbourFacts(**n) for n in kw["neighbours"])
        return cls(**kw)

    @property
    def type_counts(self) -> dict[str, int]:
        """Neighbours per type, in AgentType order."""
        out: dict[str, int] = {}
        for t in AgentType:
            k = sum(n.type == t.name.lower() for n in self.neighbours)
            if k:
                out[t.name.lower()] = k
        return out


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


# --- facts as text (the blocks the prompt templates use) --------------------------------


def _f(v: float, nd: int = 1) -> str:
    return f"{v:.{nd}f}"


def _sgn(v: float, nd: int = 2) -> str:
    s = f"{v:+.{nd}f}"
    return s.replace("-", "+", 1) if float(s) == 0 else s  # "+0.00", never "-0.00"


def agent_name(n: AgentFacts) -> str:
    return "the target" if n.slot == 0 else f"{n.type} #{n.slot}"


def type_text(type_name: str) -> str:
    """A type as a noun: "car", ..., "road user of unknown type" (AgentType.UNKNOWN)."""
    return "road user of unknown type" if type_name == "unknown" else type_name


def count_text(k: int, type_name: str) -> str:
    """"2 cars", "1 truck", "3 of unknown type"."""
    if type_name == "unknown":
        return f"{k} of unknown type"
    return f"{k} {type_name}{'s' if k > 1 else ''}"


def size_text(n: AgentFacts) -> str:
    """"4.5 x 1.8 m", or what is assumed where the source gives no size."""
    dims = f"{_f(n.length)} x {_f(n.width)} m"
    return dims if n.size_known else f"size unknown, taken as {dims}"


def lane_change_text(t: TargetFacts) -> str | None:
    """The target's lane change in the history, with its time where known; None if none."""
    if t.lane_change is None:
        return None
    if t.lane_change_ago_s is not None:
        return f"lane change seen: to the {t.lane_change}, {_f(t.lane_change_ago_s)} s ago"
    return (f"lane change inferred: to the {t.lane_change} (moved more than half a "
            f"{LANE_WIDTH_M} m lane; lane ids unknown, so its time is unknown)")


def _recent(t: TargetFacts) -> str | None:
    """Where the target's history is shorter than VELOCITY_WINDOW_S, the span its recent
    rates come from ("over its whole 0.5 s history"); None when it is not shorter."""
    if t.history_s >= VELOCITY_WINDOW_S - 1e-6:
        return None
    if t.history_s <= 0:
        return "at t0, no earlier history"
    return f"over its whole {_f(t.history_s)} s history"


def _where(n: NeighbourFacts) -> str:
    along = ("alongside" if n.relation == "alongside"
             else f"{_f(abs(n.y))} m {n.relation}")
    side = f"{_f(abs(n.x))} m {'right' if n.x > 0 else 'left'}" if abs(n.x) >= 0.05 else "centred"
    return f"{n.lane}, {along}, {side}"


def traffic_level(facts: SceneFacts) -> str:
    """light / moderate / dense from the density (thresholds in the background step's
    knowledge)."""
    lo, hi = (2.0, 5.0) if facts.road == "highway" else (3.0, 8.0)
    return "light" if facts.density < lo else "moderate" if facts.density <= hi else "dense"


def describe(facts: SceneFacts) -> dict[str, str]:
    """Text blocks of the facts for the prompt templates: road, target, agents, statistics,
    interactions, safety, history, horizons."""
    t = facts.target
    nb = facts.neighbours
    if facts.lane_known:
        lanes = (f"lane ids known; lanes in use: {facts.lanes_left} to the left, "
                 f"{facts.lanes_right} to the right of the target's")
    else:
        lanes = f"lane ids unknown (inferred from {LANE_WIDTH_M} m lanes where needed)"
    road = (f"Road: {facts.road}, {lanes}; sensing range {_f(facts.sensing_m, 0)} m; "
            f"{_f(facts.history_s)} s of history at {_f(facts.rate_hz, 0)} Hz.")
    recent = _recent(t)
    accel_mean = (f"last 1 s mean {_sgn(t.accel_mean)}" if recent is None
                  else f"mean {_sgn(t.accel_mean)} {recent}")
    target = (f"Target: {type_text(t.type)} ({size_text(t)}), speed {_f(t.speed, 2)} "
              f"m/s (history mean {_f(t.speed_mean, 2)}, range {_f(t.speed_min, 2)}-"
              f"{_f(t.speed_max, 2)}), acceleration {_sgn(t.accel)} m/s^2 ({accel_mean}), "
              f"heading {_sgn(t.heading_deg, 1)} deg, lateral speed "
              f"{_sgn(t.vx)} m/s (+ right).")
    if nb:
        agents = "\n".join(
            f"- {agent_name(n)} ({_body(n)}): {_where(n)}; speed "
            f"{_f(n.speed, 2)} m/s, heading {_sgn(n.heading_deg, 1)} deg, acceleration "
            f"{_sgn(n.accel)} m/s^2; {n.direction}" for n in nb)
        interactions = "\n".join(_interaction_line(n) for n in nb)
    else:
        agents = (f"- none: no other road users within sensing range "
                  f"({_f(facts.sensing_m, 0)} m).")
        interactions = "- none: the target is alone on the road."
    counts = ", ".join(count_text(k, name) for name, k in facts.type_counts.items()) or "none"
    speeds = [n.speed for n in nb]
    spread = (f"; their speeds {_f(min(speeds))}-{_f(max(speeds))} m/s (mean "
              f"{_f(sum(speeds) / len(speeds))})" if speeds else "")
    statistics = (f"Statistics: {len(nb)} other road users ({counts}); density "
                  f"{_f(facts.density)} {facts.density_unit} ({traffic_level(facts)} "
                  f"traffic){spread}.")
    safety_lines = [f"- {agent_name(n)}: " + ", ".join(
        part for part in (f"TTC {_f(n.ttc)} s" if n.ttc is not None else "",
                          f"THW {_f(n.thw, 2)} s" if n.thw is not None else "",
                          f"distance {_f(n.distance)} m") if part)
        for n in nb if n.ttc is not None or n.thw is not None]
    safety = "\n".join(safety_lines) or ("- none: no agent is closing in the target's path "
                                         "(no finite TTC) and none is followed closely.")
    return {"road": road, "target": target, "agents": agents, "statistics": statistics,
            "interactions": interactions, "safety": safety, "history": _history(facts),
            "horizons": ", ".join(f"{h} s" for h in facts.horizons_s)}


def _body(n: NeighbourFacts) -> str:
    return size_text(n) if n.type != "unknown" else f"type unknown; {size_text(n)}"


def _interaction_line(n: NeighbourFacts) -> str:
    closing = (f" (closing {_f(n.closing)} m/s)" if n.closing > 0.05
               else " (opening)" if n.closing < -0.05 else "")
    cut = "; CUT-IN" if n.cut_in else ""
    gap = "overlapping" if n.relation == "alongside" else f"gap {_f(n.gap)} m"
    return (f"- {agent_name(n)}, {n.lane}, {n.relation}: {gap}, relative speed "
            f"{_sgn(n.rel_speed)} m/s{closing}, drift toward the target's lane "
            f"{_sgn(n.drift)} m/s; {n.direction}{cut}")


def _history(facts: SceneFacts) -> str:
    t = facts.target
    lane = lane_change_text(t)
    if lane is None:
        lane = "no lane change seen" if facts.road == "highway" else "lanes unknown"
    cues = [f"lane-change cue: {t.lane_cue}" if t.lane_cue else "",
            f"turn cue: {t.turn_cue}" if t.turn_cue else ""]
    cue = "; ".join(c for c in cues if c) or "no lane-change or turn cue"
    over = "over the last 1 s" if (recent := _recent(t)) is None else recent
    return (f"- {lane}; lateral speed {_sgn(t.vx)} m/s {over}, lateral shift "
            f"{_sgn(t.lateral_shift)} m over {_f(t.history_s)} s (+ right)\n"
            f"- yaw rate {_sgn(t.yaw_rate_deg_s, 1)} deg/s, heading change "
            f"{_sgn(t.heading_change_deg, 1)} deg (+ left); speed {_f(t.speed, 2)} m/s, "
            f"history mean {_f(t.speed_mean, 2)} m/s, acceleration {_sgn(t.accel_mean)} "
            f"m/s^2 {over}\n- {cue}")
