"""CommonRoad scenario XML (2018b and 2020a) -> TrackTable of the dynamic obstacles.

Engines: `engine="commonroad-io"` reads through `CommonRoadFileReader` (commonroad-io
2022.1 reads both 2018b `<obstacle><role>dynamic</role>` and 2020a `<dynamicObstacle>`
files); `engine="xml"` is our own lxml parser of the same elements (used for files
commonroad-io refuses, e.g. a 2018b obstacle without `<initialState>`, a
non-numeric value, or a version it does not know); `"auto"` (default) tries
commonroad-io and falls back to the XML parser with a logged note. Both give the same
rows. Source lines in error messages come from lxml (parsed only when a problem is
found on the commonroad-io path).

Rows: every state of a dynamic obstacle with a trajectory -- its initial state and the
trajectory's states -- at `frame = time_step`, `t = time_step * dt`; position (m, the
scenario's frame, kept as is), orientation -> heading, |velocity| -> speed,
acceleration where stored. Missing orientation / velocity / acceleration are derived
from positions. Interval values (uncertain states) are replaced by their midpoint. A
trajectory state identical to the initial state (same time step and position) is
dropped silently; differing states at one time step are a duplicate-frame error.
Obstacles with set-based predictions only contribute their initial state. Obstacle
types car/taxi/priorityVehicle/parkedVehicle -> CAR, truck, bus, bicycle, pedestrian,
motorcycle; others UNKNOWN. length/width from a rectangle shape (a circle gives its
diameter, other shapes 0). Each file is one recording; `meta["recording_names"]` holds
its benchmark id and `meta["recording_groups"]` its scenario group (the benchmark id
without its `_<config>_<T|S>-<n>` suffix: `USA_US101-10_1_T-1` and `USA_US101-10_3_T-1`
are one group, cut from one stretch of the same recording), which splits keep together.

Lanes and frame (lanelets.py): where the file has a lanelet network, each row gets the
lane number of the lanelet its centre lies in (1 = leftmost, growing to the right,
lane_sign +1; -1 outside every lanelet) and `direction` 1 or 2 (along or against the
network's reference chain). `frame="auto"` (default) moves the tracks into the road
frame (x along the road, y to its left, heading relative to the road) where the network
is a road, and keeps the map frame where it is not (an intersection); `"road"` insists
(an error without lanelets or for a network that is not a road), `"map"` never moves
them. `meta["frame"]` says which frame each recording is in. Without lanelets: lane -1,
lane_sign 0, map frame.

Time-step check: the median ratio of speeds derived from positions (distance /
(steps * dt)) to the stored velocities must lie in [0.8, 1.25]; otherwise the file is
refused with the likely time step (dt * ratio rounded to a common value) unless the
caller passes `dt=` explicitly, which is then used and the check skipped.
"""

from __future__ import annotations

import logging
import math
import re
from pathlib import Path

import numpy as np
import pandas as pd

from cotdrive_jax.data import validate as V
from cotdrive_jax.data.readers.lanelets import RoadNetwork, parse_lanelets, project
from cotdrive_jax.data.tracks import (
    AgentType,
    TrackError,
    TrackTable,
    derive_kinematics,
)

log = logging.getLogger(__name__)

COMMON_DT = (0.01, 0.02, 0.04, 0.05, 0.08, 0.1, 0.2, 0.25, 0.4, 0.5, 1.0)
TYPES = {"car": AgentType.CAR, "taxi": AgentType.CAR, "priorityvehicle": AgentType.CAR,
         "parkedvehicle": AgentType.CAR, "truck": AgentType.TRUCK, "bus": AgentType.BUS,
         "bicycle": AgentType.BICYCLE, "pedestrian": AgentType.PEDESTRIAN,
         "motorcycle": AgentType.MOTORCYCLE}
FIELDS = ("obstacle_id", "time_step", "x", "y", "orientation", "velocity", "acceleration")
MIN_SPEED_FOR_DT = 0.5  # m/s
FRAMES = ("auto", "road", "map")
# Benchmark ids end in _<map config>_<T|S|I>-<n>: the rest names the recording stretch.
_GROUP_SUFFIX = re.compile(r"_\d+_[A-Z]+-\d+$")


def scenario_group(benchmark_id: str) -> str:
    """`USA_US101-10_3_T-1` -> `USA_US101-10` (the id itself where it has no suffix)."""
    return _GROUP_SUFFIX.sub("", benchmark_id) or benchmark_id


def _mid(v):
    """A float from an exact value or an Interval/AngleInterval (midpoint)."""
    if v is None:
        return math.nan
    if hasattr(v, "start") and hasattr(v, "end"):
        return 0.5 * (float(v.start) + float(v.end))
    return float(v)


# ------------------------------------------------------------------ commonroad-io


def _read_cr_io(path: Path) -> tuple[dict, pd.DataFrame]:
    # deferred: commonroad-io loads shapely and its XML stack (~1 s); the lxml path needs none of it
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.geometry.shape import Circle, Rectangle
    from commonroad.prediction.prediction import TrajectoryPrediction

    reader = CommonRoadFileReader(str(path))
    scenario, _ = reader.open()
    rows: dict[str, list] = {k: [] for k in FIELDS}
    per_obstacle: dict[int, tuple[str, float, float]] = {}
    for ob in scenario.dynamic_obstacles:
        states = [ob.initial_state]
        if isinstance(ob.prediction, TrajectoryPrediction):
            states += list(ob.prediction.trajectory.state_list)
        shape = ob.obstacle_shape
        if isinstance(shape, Rectangle):
            size = (float(shape.length), float(shape.width))
        elif isinstance(shape, Circle):
            size = (2.0 * float(shape.radius),) * 2
        else:
            size = (0.0, 0.0)
        otype = ob.obstacle_type.value if ob.obstacle_type is not None else "unknown"
        per_obstacle[int(ob.obstacle_id)] = (str(otype), *size)
        for s in states:
            pos = getattr(s, "position", None)
            xy = (np.asarray(pos, np.float64)[:2] if isinstance(pos, np.ndarray)
                  else (math.nan, math.nan))
            rows["obstacle_id"].append(int(ob.obstacle_id))
            ts = getattr(s, "time_step", None)
            if hasattr(ts, "start"):  # an interval: its start
                ts = ts.start
            rows["time_step"].append(math.nan if ts is None else float(ts))
            rows["x"].append(float(xy[0]))
            rows["y"].append(float(xy[1]))
            rows["orientation"].append(_mid(getattr(s, "orientation", None)))
            rows["velocity"].append(_mid(getattr(s, "velocity", None)))
            rows["acceleration"].append(_mid(getattr(s, "acceleration", None)))
    head = {"dt": float(scenario.dt), "benchmark_id": str(scenario.scenario_id),
            "version": getattr(reader, "_commonroad_version", None),
            "obstacles": per_obstacle, "lines": None}
    return head, pd.DataFrame(rows, columns=list(FIELDS))


# ----------------------------------------------------------------------- own XML


def _text(node, path: str):
    """Text of node/path: the exact value, or an interval's midpoint as a string."""
    el = node.find(path)
    if el is None:
        return None
    ex = el.find("exact")
    if ex is not None:
        return (ex.text or "").strip()
    a, b = el.find("intervalStart"), el.find("intervalEnd")
    if a is not None and b is not None:
        try:
            return repr(0.5 * (float(a.text) + float(b.text)))
        except (TypeError, ValueError):
            return (a.text or "").strip()
    return (el.text or "").strip() or None


def _read_xml(path: Path) -> tuple[dict, pd.DataFrame]:
    # deferred: only this XML fallback reads with lxml
    from lxml import etree

    try:
        root = etree.parse(str(path)).getroot()
    except (etree.XMLSyntaxError, OSError) as e:
        raise TrackError(f"not a readable XML file: {e}", path=path) from e
    if root.tag != "commonRoad":
        raise TrackError(f"root element is <{root.tag}>, expected <commonRoad>", path=path,
                         row=root.sourceline)
    obstacles = list(root.iterfind("dynamicObstacle"))
    obstacles += [o for o in root.iterfind("obstacle")
                  if (o.findtext("role") or "").strip() == "dynamic"]
    rows: dict[str, list] = {k: [] for k in FIELDS}
    lines: list[int] = []
    per_obstacle: dict[int, tuple[str, float, float]] = {}
    for ob in obstacles:
        oid = ob.get("id")
        states = []
        init = ob.find("initialState")
        if init is not None:
            states.append(init)
        states += list(ob.iterfind("trajectory/state"))
        otype = (ob.findtext("type") or "unknown").strip()
        rect = ob.find("shape/rectangle")
        circ = ob.find("shape/circle")
        try:
            if rect is not None:
                size = (float(rect.findtext("length")), float(rect.findtext("width")))
            elif circ is not None:
                size = (2.0 * float(circ.findtext("radius")),) * 2
            else:
                size = (0.0, 0.0)
        except (TypeError, ValueError):
            size = (0.0, 0.0)
        try:
            per_obstacle[int(oid)] = (otype, *size)
        except (TypeError, ValueError):
            pass
        for s in states:
            rows["obstacle_id"].append(oid)
            t = s.find("time")
            ts = None
            if t is not None:
                ts = t.findtext("exact")
                if ts is None:
                    ts = t.findtext("intervalStart")
            rows["time_step"].append(ts.strip() if ts is not None else None)
            rows["x"].append(_strip(s.findtext("position/point/x")))
            rows["y"].append(_strip(s.findtext("position/point/y")))
            rows["orientation"].append(_text(s, "orientation"))
            rows["velocity"].append(_text(s, "velocity"))
            rows["acceleration"].append(_text(s, "acceleration"))
            lines.append(s.sourceline or 0)
    try:
        dt = float(root.get("timeStepSize"))
    except (TypeError, ValueError) as e:
        raise TrackError(f"timeStepSize must be a number, got {root.get('timeStepSize')!r}",
                         path=path, row=root.sourceline, column="timeStepSize") from e
    head = {"dt": dt, "benchmark_id": root.get("benchmarkID") or path.stem,
            "version": root.get("commonRoadVersion"), "obstacles": per_obstacle,
            "lines": np.asarray(lines, np.int64)}
    return head, pd.DataFrame(rows, columns=list(FIELDS), dtype=object)


def _strip(s):
    return s.strip() if isinstance(s, str) else s


def _line_of_text(path: Path, needle: bytes) -> int | None:
    data = path.read_bytes()
    i = data.find(needle)
    return None if i < 0 else data.count(b"\n", 0, i) + 1


# ------------------------------------------------------------------------ reader


def read_commonroad(path: str | Path, *, recording: int = 1, dt: float | None = None,
                    skip_bad_tracks: bool = False, engine: str = "auto",
                    frame: str = "auto") -> TrackTable:
    """Read the dynamic obstacles of one CommonRoad scenario file into a TrackTable."""
    path = Path(path)
    if engine not in ("auto", "commonroad-io", "xml"):
        raise ValueError(f"engine must be 'auto', 'commonroad-io' or 'xml', got {engine!r}")
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    if not path.exists():
        raise TrackError("no such file", path=path)
    if path.stat().st_size == 0:
        raise TrackError("empty file (no data)", path=path, row=1)
    used = engine
    if engine in ("auto", "commonroad-io"):
        try:
            head, df = _read_cr_io(path)
            used = "commonroad-io"
        except Exception as e:  # commonroad-io raises bare Exception/AssertionError
            if engine == "commonroad-io":
                raise TrackError(f"commonroad-io cannot read the file: "
                                 f"{type(e).__name__}: {e}", path=path) from e
            log.info("%s: commonroad-io failed (%s: %s); using the XML parser", path,
                     type(e).__name__, e)
            head, df = _read_xml(path)
            used = "xml"
    else:
        head, df = _read_xml(path)
    if len(df) == 0:
        log.warning("%s: no dynamic obstacles with states; the recording is empty", path)

    n = len(df)
    oid_raw = V.as_float(df["obstacle_id"])
    oid_raw = np.where(oid_raw == np.round(oid_raw), oid_raw, np.nan)
    keys = V.track_key(np.full(n, recording), oid_raw)
    # Identical repeat of the initial state (same time step and position): drop.
    ts0, x0, y0 = (V.as_float(df[c]) for c in ("time_step", "x", "y"))
    order = np.lexsort((ts0, keys))
    k, t_, xx, yy = keys[order], ts0[order], x0[order], y0[order]
    rep = np.r_[False, (k[1:] == k[:-1]) & (t_[1:] == t_[:-1]) & (xx[1:] == xx[:-1])
                & (yy[1:] == yy[:-1])]
    if rep.any():
        drop = np.zeros(n, bool)
        drop[order[rep]] = True
        df = df[~drop].reset_index(drop=True)
        keys = keys[~drop]
        if head["lines"] is not None:
            head["lines"] = head["lines"][~drop]
        n = len(df)
    problems = V.Problems(path, keys, head["lines"])
    num = V.numeric_columns(problems, df, ("obstacle_id", "time_step", "x", "y"),
                            integer=("obstacle_id", "time_step"))
    for c in ("orientation", "velocity", "acceleration"):
        present = df[c].notna().to_numpy()
        v = V.as_float(df[c])
        problems.flag(present & ~np.isfinite(v), c, "not a finite number",
                      detail=lambda i, c=c: f"got {df[c].iloc[i]!r}")
        num[c] = v
    V.check_frames(problems, keys, num["time_step"], "time", agent=num["obstacle_id"])
    if problems.issues and problems.lines is None:
        problems.lines = _xml_lines(path, num["obstacle_id"], num["time_step"])
    keep, report = problems.resolve(skip_bad_tracks)
    idx = np.flatnonzero(keep)
    idx = idx[np.lexsort((num["time_step"][idx], keys[idx]))]

    file_dt = head["dt"]
    if not (math.isfinite(file_dt) and file_dt > 0) and dt is None:
        raise TrackError(f"timeStepSize must be positive, got {file_dt}", path=path,
                         row=_line_of_text(path, b"timeStepSize"), column="timeStepSize")
    use_dt = float(dt) if dt is not None else file_dt
    step = num["time_step"][idx]
    x, y = num["x"][idx], num["y"][idx]
    vel = np.abs(num["velocity"][idx])
    if dt is None:
        ratio, npairs = V.speed_ratio(keys[idx], step, x, y, vel, 1.0 / use_dt,
                                      min_speed=MIN_SPEED_FOR_DT)
        if not V.ratio_ok(ratio):
            likely = V.nearest_choice(use_dt * ratio, COMMON_DT)
            raise TrackError(
                f"timeStepSize {use_dt:g} s disagrees with the stored velocities: speeds "
                f"from positions are {ratio:.3g} x the stored ones over {npairs} moving "
                f"state pairs; the time step is likely {likely:g} s (dt * ratio = "
                f"{use_dt * ratio:.3g} s). Pass dt={likely:g} to read it with that time "
                f"step", path=path, row=_line_of_text(path, b"timeStepSize"),
                column="timeStepSize")

    rec = np.full(len(idx), recording, np.int32)
    agent = num["obstacle_id"][idx].astype(np.int64)
    t = step * use_dt
    ori = num["orientation"][idx]
    # Headings follow the motion (tracks.motion_heading); the orientation column only
    # where it agrees with the path (NaN orientation = missing).
    kin = derive_kinematics(rec, agent, t, x, y, heading=ori)
    acc = num["acceleration"][idx]
    obs = head["obstacles"]
    info = [obs.get(int(a), ("unknown", 0.0, 0.0)) for a in np.unique(agent)]
    uniq = np.unique(agent)
    tix = np.searchsorted(uniq, agent)
    type_of = np.array([int(TYPES.get(i[0].lower(), AgentType.UNKNOWN)) for i in info],
                       np.int8)
    len_of = np.array([i[1] for i in info], np.float32)
    wid_of = np.array([i[2] for i in info], np.float32)
    heading = kin["heading"]
    road = _road(path, frame, agent, x, y, heading)
    cols = {
        "recording": rec, "agent": agent, "frame": step.astype(np.int64), "t": t,
        "x": road["x"], "y": road["y"], "heading": road["heading"],
        "speed": np.where(np.isfinite(vel), vel, kin["speed"]),
        "accel": np.where(np.isfinite(acc), acc, kin["accel"]),
        "lane": road["lane"], "lane_sign": road["lane_sign"],
        "direction": road["direction"],
        "agent_type": type_of[tix] if len(uniq) else np.zeros(0, np.int8),
        "length": len_of[tix] if len(uniq) else np.zeros(0, np.float32),
        "width": wid_of[tix] if len(uniq) else np.zeros(0, np.float32),
    }
    meta = {"source": "commonroad", "frame_rate": 1.0 / use_dt,
            "files": {recording: str(path)},
            "recording_names": {recording: head["benchmark_id"]},
            "recording_groups": {recording: scenario_group(head["benchmark_id"])},
            "frame": {recording: road["frame"]},
            **({"lane_markings": {recording: road["markings"]}} if road["markings"] else {}),
            "commonroad_version": {recording: head["version"]},
            "commonroad_engine": used,
            "dt_source": "explicit" if dt is not None else "file", **report}
    return TrackTable(cols, meta)


def _road(path: Path, frame: str, agent, x, y, heading) -> dict:
    """Lanes, directions and (where asked or a road) the road frame of the rows."""
    n = len(x)
    out = {"x": x, "y": y, "heading": heading, "lane": np.full(n, -1, np.int32),
           "lane_sign": np.zeros(n, np.int8), "direction": np.zeros(n, np.int8),
           "frame": "map", "markings": None}
    lanelets = parse_lanelets(path)
    if not lanelets:
        if frame == "road":
            raise TrackError("frame='road' needs a lanelet network; the file has no "
                             "<lanelet>", path=path)
        return out
    net = RoadNetwork(lanelets)
    where = net.locate(x, y)
    known = where >= 0
    lid = np.where(known, where, net.ids[0])
    number = np.array([net.lane_number[int(i)] for i in net.ids], np.int32)
    dirn = np.array([net.direction[int(i)] for i in net.ids], np.int8)
    pos = np.searchsorted(net.ids, lid)
    out["lane"] = np.where(known, number[pos], -1).astype(np.int32)
    out["lane_sign"] = known.astype(np.int8)
    # One direction per track: the majority of its rows on lanelets; a track on none
    # goes by its heading against the direction-1 reference's tangent.
    row_dir = np.where(known, dirn[pos], 0)
    _, _, tangent = project(np.c_[x, y], net.references[min(net.references)])
    against = (np.cos(heading - tangent) < 0).astype(np.float64)
    uniq, inv = np.unique(agent, return_inverse=True)
    ones = np.bincount(inv, row_dir == 1, len(uniq))
    twos = np.bincount(inv, row_dir == 2, len(uniq))
    mostly_against = np.bincount(inv, against, len(uniq)) > np.bincount(inv) / 2
    track_dir = np.where(ones > twos, 1, np.where(twos > ones, 2,
                                                  np.where(mostly_against, 2, 1)))
    out["direction"] = track_dir[inv].astype(np.int8)
    is_road = frame != "map" and net.is_road()
    if frame == "road" and not is_road:
        raise TrackError("frame='road': the lanelet network is not a road (a lanelet runs "
                         "more than 30 deg off its reference chain, e.g. an intersection)",
                         path=path)
    if is_road:
        s, d, h = net.to_road(x, y, heading, out["direction"])
        out.update(x=s, y=d, heading=h.astype(np.float32), frame="road")
        lines = {int(k): net.lane_lines(k) for k in net.references}
        out["markings"] = (lines[1] if list(lines) == [1]
                           else {str(k): v for k, v in lines.items()})
    return out


def _xml_lines(path: Path, obstacle_id: np.ndarray, time_step: np.ndarray) -> np.ndarray:
    """Source lines of (obstacle, time step) rows, matched by order of occurrence."""
    try:
        head, df = _read_xml(path)
    except TrackError:
        return np.zeros(len(obstacle_id), np.int64)
    lines = head["lines"]
    a = np.c_[V.as_float(df["obstacle_id"]), V.as_float(df["time_step"])]
    b = np.c_[obstacle_id, time_step]
    out = np.zeros(len(b), np.int64)

    def occ(m):  # occurrence index of each (id, step), to match repeats in order
        key = pd.DataFrame(m).fillna(-1.0)
        return key.groupby([0, 1], sort=False).cumcount().to_numpy()
    ka = pd.DataFrame({"i": a[:, 0], "t": a[:, 1], "o": occ(a), "line": lines})
    kb = pd.DataFrame({"i": b[:, 0], "t": b[:, 1], "o": occ(b), "row": np.arange(len(b))})
    m = kb.merge(ka, on=["i", "t", "o"], how="left")
    out[m["row"].to_numpy()] = m["line"].fillna(0).to_numpy(np.int64)
    return out
