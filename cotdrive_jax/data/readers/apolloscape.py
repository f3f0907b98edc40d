"""ApolloScape trajectory-prediction text files (`prediction_train/*.txt`, test files).

Each line: `frame_id object_id object_type x y z length width height heading`,
whitespace-separated, no header. Object types: 1 small vehicle (CAR), 2 big vehicle
(TRUCK), 3 pedestrian, 4 cyclist (motor or bicycle; BICYCLE), 5 others (UNKNOWN).
Positions are metres in the map frame, which urban sources keep (no normalisation);
`z` and `height` are dropped. The data is sampled at 2 Hz with frame ids stepping by
one per sample, so `t = frame_id / frame_rate` with `frame_rate` an option (default
2.0). Each file is one recording; lane is unknown (-1, lane_sign 0).

Kinematics: speed and acceleration come from the positions (`derive_kinematics`,
central differences). Heading (`heading="auto"`, the default): the heading rule of
`cotdrive_jax.data.tracks` (module docstring, "Headings") with the file's heading
column: the path's direction where the agent moves (at least `min_move_m` = 0.5 m over
1 s), the column only where it agrees with the path within `agree_deg` (15 deg) or where
the agent never moves (a parked car, a pedestrian standing throughout), and a standing
agent keeps its last moving heading (its first before it has moved). Real files need
this: their column is within 30 deg of the direction of motion for only about a third
of the steps of cars above 2 m/s, so taking it where an agent is slow (as this reader
did) turned standing agents into turns and rotated their windows at random (issue 14).
`heading="derived"` is the same rule without the column (a track that never moves
heads 0); `heading="file"` uses the column as is.

Frame-rate check (`check_rate=True`): derived speeds scale with `frame_rate`, so a wrong
rate shows in them. The median speed of the moving vehicles (types 1 and 2, rows with a
derived speed of at least `slow_speed`) must lie in [`min_vehicle_speed`,
`max_vehicle_speed`] = [1.5, 30] m/s by default: above 30 m/s (108 km/h) the typical
moving vehicle of a city scene would be speeding on a motorway, below 1.5 m/s (5 km/h)
it would move no faster than walking pace over the whole file. Outside, the
`TrackError` names the file, the median and the rate at which it would be plausible
(ApolloScape's 2 Hz where it fits). Typical urban medians (5-12 m/s) make the upper bound
catch a rate 3-5x too high (2 Hz data read at 10 Hz); the lower bound catches a rate 4x
too low only where the true median is below 6 m/s: slow but plausible city traffic
overlaps what a too-low rate makes of faster traffic, so the lower bound stays loose
rather than refuse real congested files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cotdrive_jax.data import validate as V
from cotdrive_jax.data.tracks import (
    HEADING_AGREE_DEG,
    MIN_MOVE_M,
    AgentType,
    TrackError,
    TrackTable,
    derive_kinematics,
    wrap_angle,
)

COLUMNS = ("frame_id", "object_id", "object_type", "x", "y", "z", "length", "width",
           "height", "heading")
TYPES = {1: AgentType.CAR, 2: AgentType.TRUCK, 3: AgentType.PEDESTRIAN,
         4: AgentType.BICYCLE, 5: AgentType.UNKNOWN}
VEHICLE_CODES = (1, 2)  # object types whose speed the frame-rate check looks at
PUBLISHED_RATE = 2.0  # Hz, ApolloScape's sampling
CANDIDATE_RATES = (1.0, 2.0, 2.5, 5.0, 10.0, 12.5, 15.0, 20.0, 25.0, 30.0)
MIN_VEHICLE_SPEED = 1.5  # m/s, default lower bound on the median moving vehicle speed
MAX_VEHICLE_SPEED = 30.0  # m/s, default upper bound
PLAUSIBLE_MEDIAN = (MIN_VEHICLE_SPEED, MAX_VEHICLE_SPEED)
TYPICAL_SPEED = 8.0  # m/s, for picking a rate when 2 Hz does not fit


def read_apolloscape(path: str | Path, *, recording: int = 1, frame_rate: float = 2.0,
                     skip_bad_tracks: bool = False, heading: str = "auto",
                     slow_speed: float = 0.5, check_rate: bool = True,
                     min_vehicle_speed: float = MIN_VEHICLE_SPEED,
                     max_vehicle_speed: float = MAX_VEHICLE_SPEED,
                     min_move_m: float = MIN_MOVE_M,
                     agree_deg: float = HEADING_AGREE_DEG) -> TrackTable:
    """Read one ApolloScape prediction file (one recording) into a TrackTable.

    `slow_speed` (m/s): vehicles slower than this are left out of the frame-rate check.
    `min_move_m`, `agree_deg`: the heading rule's (tracks.motion_heading).
    """
    if heading not in ("auto", "file", "derived"):
        raise ValueError(f"heading must be 'auto', 'file' or 'derived', got {heading!r}")
    path = Path(path)
    tt = V.read_text_table(path, whitespace=True, header=False, names=COLUMNS)
    df = tt.frame
    n = len(df)
    oid = V.as_float(df["object_id"])
    oid = np.where(oid == np.round(oid), oid, np.nan)
    keys = V.track_key(np.full(n, recording), oid)
    problems = V.Problems(path, keys, tt.lines)
    V.flag_bad_lines(problems, tt, V.bad_line_keys(tt, recording, "object_id"))
    num = V.numeric_columns(problems, df, COLUMNS,
                            integer=("frame_id", "object_id", "object_type"))
    V.check_frames(problems, keys, num["frame_id"], "frame_id", agent=num["object_id"])
    keep, report = problems.resolve(skip_bad_tracks)
    idx = np.flatnonzero(keep)
    idx = idx[np.lexsort((num["frame_id"][idx], keys[idx]))]

    rec = np.full(len(idx), recording, np.int32)
    agent = num["object_id"][idx].astype(np.int64)
    frame = num["frame_id"][idx]
    t = frame / float(frame_rate)
    x, y = num["x"][idx], num["y"][idx]
    file_heading = wrap_angle(num["heading"][idx]).astype(np.float32)
    kin = derive_kinematics(rec, agent, t, x, y,
                            heading=None if heading == "derived" else file_heading,
                            min_move_m=min_move_m, agree_deg=agree_deg)
    hd = file_heading if heading == "file" else kin["heading"]
    otype = num["object_type"][idx]
    if check_rate:
        _check_rate(path, kin["speed"], otype, float(frame_rate), slow_speed,
                    (min_vehicle_speed, max_vehicle_speed))
    types = np.zeros(len(idx), np.int8)
    for c, a in TYPES.items():
        types[otype == c] = int(a)
    cols = {"recording": rec, "agent": agent, "frame": frame.astype(np.int64), "t": t,
            "x": x, "y": y, "heading": hd, "speed": kin["speed"], "accel": kin["accel"],
            "lane": np.full(len(idx), -1, np.int32), "lane_sign": np.zeros(len(idx), np.int8),
            "agent_type": types, "length": num["length"][idx], "width": num["width"][idx]}
    meta = {"source": "apolloscape", "frame_rate": float(frame_rate),
            "files": {recording: str(path)}, "recording_names": {recording: path.stem},
            **report}
    return TrackTable(cols, meta)


def likely_rate(median_speed: float, frame_rate: float,
                bounds: tuple[float, float] = PLAUSIBLE_MEDIAN) -> float:
    """A frame rate at which `median_speed` (measured at `frame_rate`) is plausible.

    Speeds scale with the rate: at rate r the median is median_speed * r / frame_rate.
    ApolloScape's 2 Hz wins when it gives a median within `bounds`, else the candidate
    rate whose median is nearest a typical urban speed.
    """
    def at(r: float) -> float:
        return median_speed * r / frame_rate

    lo, hi = bounds
    if lo <= at(PUBLISHED_RATE) <= hi:
        return PUBLISHED_RATE
    target = TYPICAL_SPEED * frame_rate / max(median_speed, 1e-9)
    return V.nearest_choice(target, CANDIDATE_RATES)


def _check_rate(path: Path, speed: np.ndarray, otype: np.ndarray, frame_rate: float,
                slow_speed: float, bounds: tuple[float, float]) -> None:
    lo, hi = bounds
    if not 0 <= lo < hi:
        raise ValueError(f"need 0 <= min_vehicle_speed < max_vehicle_speed, got {bounds}")
    moving = np.isin(otype, VEHICLE_CODES) & (speed >= slow_speed)
    if not moving.any():
        return
    median = float(np.median(speed[moving]))
    if lo <= median <= hi:
        return
    rate = likely_rate(median, frame_rate, bounds)
    side, limit, wrong = (("above", hi, "too high") if median > hi else
                          ("below", lo, "too low"))
    raise TrackError(
        f"median speed of the moving vehicles is {median:.3g} m/s at frame_rate "
        f"{frame_rate:g} Hz ({int(moving.sum())} rows), implausible {side} {limit:g} m/s "
        f"for city traffic, so frame_rate is likely {wrong}: the frames are likely at "
        f"{rate:g} Hz (median {median * rate / frame_rate:.3g} m/s); pass "
        f"frame_rate={rate:g} (or widen min_vehicle_speed/max_vehicle_speed, or "
        f"check_rate=False)", path=path, column="frame_id")
