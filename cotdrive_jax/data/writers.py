"""TrackTable -> dataset files: highD v1.0 CSVs and ApolloScape prediction txt.

highD (`write_highd`): per recording NN (two digits) three files with highD's exact column
names, `NN_tracks.csv`, `NN_tracksMeta.csv`, `NN_recordingMeta.csv`. The input is a
highway TrackTable in the normalised world frame (+x direction of travel, +y the driver's
left, centre positions, metres) in one of two forms, told apart by its lane markings:

  * one carriageway: meta["lane_markings"][recording] = world y of the lane lines, left
    to right (a list), lanes as SUMO lane indices (lane_sign -1, 0 = rightmost). It is
    written as highD's lower carriageway, drivingDirection 2, with y_img = y0 - y_world,
    the offset y0 putting the topmost (upper carriageway) marking at y = 8.5 m with a
    4.5 m median between the carriageways. lowerLaneMarkings = the table's lines;
    upperLaneMarkings = the same main lanes mirrored across the median (an empty
    carriageway: plausible geometry only). Rows with lane_sign -1 map as laneId =
    first_lower + (num_lower_lanes - 1 - lane); an acceleration lane (the simulator's
    lane 0 with a ramp) is the last lower strip, its own laneId beyond the rightmost main
    lane. Other rows get the laneId of the strip holding their centre. No row may be of
    direction 1 here.
  * both carriageways, as `read_highd` gives them (and the two-carriageway simulator
    returns): meta["lane_markings"][recording] = {"upper": [...], "lower": [...]} in the
    reader's convention, `direction` 1 or 2 per row (0 counts as 2), `lane` the highD
    laneId (lane_sign -1 on direction 1, +1 on direction 2; rows without one get the
    strip holding their centre). The reader's mirroring is undone exactly:
    direction 2: x_img = x_world, y_img = -y_world; direction 1: x_img = -x_world,
    y_img = y_world, velocities and accelerations likewise, so reading the files back
    gives the table again (to the files' two decimals).

Both forms, in the image-like frame (y pointing down):

  - x, y = the bounding box's upper-left corner = centre - (length, width) / 2; `width` is
    the box extent along x (the vehicle's length), `height` along y (its width);
  - xVelocity, yVelocity = speed (cos, sin)(heading) mirrored as the position (direction
    2: (+, -), direction 1: (-, +), so direction 1 has xVelocity < 0); xAcceleration =
    accel cos(heading), mirrored the same; yAcceleration = d(yVelocity)/dt per track;
  - frames and ids as in the table (1-based from the simulator; shifted to start at 1 if
    a table starts lower); rows ordered by id, then frame, as highD;
  - laneId counts the strips between all markings from the top of the image: 1 = above
    the first upper line, the upper lanes, the median, then the lower lanes from
    first_lower = len(upper) + 2 downwards; a larger laneId is further to the driver's
    right on direction 2 and further to the LEFT on direction 1 (highD's convention);
  - neighbours per frame within one carriageway, from the same lane and the lanes to
    the driver's left (direction 2: laneId - 1, direction 1: laneId + 1) and right: in a
    neighbour lane the vehicle whose box overlaps the ego's longitudinally is
    "alongside", the next one ahead in the direction of travel "preceding", behind
    "following"; 0 where none;
  - dhw = gap from the ego's front bumper to the preceding vehicle's rear bumper (m),
    thw = dhw / |xVelocity|, ttc = dhw / (|xVelocity| - |precedingXVelocity|) when
    closing in; all 0 where no preceding vehicle (or no closing speed for ttc), as highD;
    precedingXVelocity is the preceding vehicle's (signed) xVelocity.
    frontSightDistance = front bumper to the section's end in the direction of travel,
    backSightDistance = rear bumper to its start (meta["section_length_m"], else the
    furthest box edge; direction 1 travels from image x = section length towards 0);
  - tracksMeta: drivingDirection per track; min/max/meanXVelocity of the signed
    xVelocity; minDHW / minTHW / minTTC over the positive values, -1 where none (highD);
    numLaneChanges = laneId changes along the track; class "Car" or "Truck" (buses count
    as trucks, as in highD); traveledDistance = path length of the centre;
  - recordingMeta: frameRate = the table's rate (10 for the simulator; highD says 25),
    locationId 0 (= simulated), speedLimit in m/s (-1 unknown), month/weekDay/startTime
    fixed placeholders; numbers with two decimals, as highD.

ApolloScape (`write_apolloscape`): one text file per recording, lines
`frame_id object_id object_type x y z length width height heading`, space separated,
sorted by frame then object id; types 1 small vehicle, 2 big vehicle (bus/truck),
3 pedestrian, 4 (motor)cyclist, 5 other; x, y the centre in the map frame, z = 0, heading
radians counter-clockwise from +x. The table has no height: a per-type typical height is
written. Simulated files are named `NN_urban.txt` (`apolloscape_name`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from cotdrive_jax.data.tracks import AgentType, TrackTable, central_difference, track_bounds
from cotdrive_jax.io_utils import atomic_path

HIGHD_TRACKS_COLUMNS = (
    "frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity", "xAcceleration",
    "yAcceleration", "frontSightDistance", "backSightDistance", "dhw", "thw", "ttc",
    "precedingXVelocity", "precedingId", "followingId", "leftPrecedingId", "leftAlongsideId",
    "leftFollowingId", "rightPrecedingId", "rightAlongsideId", "rightFollowingId", "laneId",
)
HIGHD_TRACKS_META_COLUMNS = (
    "id", "width", "height", "initialFrame", "finalFrame", "numFrames", "class",
    "drivingDirection", "traveledDistance", "minXVelocity", "maxXVelocity", "meanXVelocity",
    "minDHW", "minTHW", "minTTC", "numLaneChanges",
)
HIGHD_RECORDING_META_COLUMNS = (
    "id", "frameRate", "locationId", "speedLimit", "month", "weekDay", "startTime",
    "duration", "totalDrivenDistance", "totalDrivenTime", "numVehicles", "numCars",
    "numTrucks", "upperLaneMarkings", "lowerLaneMarkings",
)
_INT_TRACK_COLUMNS = {"frame", "id", "precedingId", "followingId", "leftPrecedingId",
                      "leftAlongsideId", "leftFollowingId", "rightPrecedingId",
                      "rightAlongsideId", "rightFollowingId", "laneId"}

UPPER_TOP_Y = 8.5  # image y of the topmost marking
MEDIAN_M = 4.5  # gap between the two carriageways' inner markings
TRUCK_TYPES = (AgentType.TRUCK, AgentType.BUS)


def highd_names(recording: int) -> tuple[str, str, str]:
    nn = f"{int(recording):02d}"
    return f"{nn}_tracks.csv", f"{nn}_tracksMeta.csv", f"{nn}_recordingMeta.csv"


def apolloscape_name(recording: int) -> str:
    return f"{int(recording):02d}_urban.txt"


def highd_markings(markings_world, num_main_lanes: int | None = None):
    """(upper_img, lower_img, y0): image y of both carriageways' lines and the offset.

    `markings_world`: world y of the lower carriageway's lines, left to right (descending).
    The upper carriageway mirrors the first `num_main_lanes` lanes across the median.
    """
    m = np.asarray(markings_world, np.float64)
    if len(m) < 2 or np.any(np.diff(m) >= 0):
        raise ValueError(f"lane markings must be >= 2 values, left to right (descending y), "
                         f"got {list(m)}")
    nm = len(m) - 1 if num_main_lanes is None else int(num_main_lanes)
    main = m[: nm + 1]
    # lower_img = y0 - m; upper = mirror of the main lines about the median's centre.
    y0 = UPPER_TOP_Y + 2 * m[0] + MEDIAN_M - main[-1]
    lower = y0 - m
    upper = np.sort(y0 - 2 * m[0] - MEDIAN_M + main)
    return upper, lower, y0


def _r2(a) -> np.ndarray:
    """Round to highD's two decimals (and turn -0.00 into 0.00)."""
    return np.round(np.asarray(a, np.float64), 2) + 0.0


_NEIGHBOURS = ("preceding", "following", "leftPreceding", "leftAlongside", "leftFollowing",
               "rightPreceding", "rightAlongside", "rightFollowing")


def _neighbours(frame, lane_id, x, length):
    """Per row: ids' row indices (-1 none) of same-lane and left/right lane neighbours.

    One carriageway, `x` along its travel: ahead = larger x, left lane = `lane_id` - 1,
    right = `lane_id` + 1 (direction 2's laneIds; direction 1's turned around).
    """
    n = len(frame)
    out = {k: np.full(n, -1, np.int64) for k in _NEIGHBOURS}
    if n == 0:
        return out
    span = float(x.max() - x.min()) + 10.0
    xs = x - x.min()
    nl = int(lane_id.max()) + 3
    code = frame.astype(np.float64) * nl + lane_id
    key = code * span + xs
    order = np.argsort(key, kind="stable")
    skey, scode = key[order], code[order]
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    # Same lane: the next / previous row in (frame, lane, x) order.
    nxt = rank + 1
    ok = (nxt < n) & (scode[np.minimum(nxt, n - 1)] == code)
    out["preceding"] = np.where(ok, order[np.minimum(nxt, n - 1)], -1)
    prv = rank - 1
    ok = (prv >= 0) & (scode[np.maximum(prv, 0)] == code)
    out["following"] = np.where(ok, order[np.maximum(prv, 0)], -1)

    def overlaps(j_sorted, valid):
        j = order[np.clip(j_sorted, 0, n - 1)]
        return valid & (np.abs(x[j] - x) < 0.5 * (length[j] + length)), j

    for side, dl in (("left", -1), ("right", +1)):
        tcode = code + dl
        start = np.searchsorted(skey, tcode * span, side="left")
        end = np.searchsorted(skey, (tcode + 1) * span, side="left")
        k = np.searchsorted(skey, tcode * span + xs, side="left")
        j_ok, i_ok = k < end, k - 1 >= start
        j_ov, j_row = overlaps(k, j_ok)
        i_ov, i_row = overlaps(k - 1, i_ok)
        along = np.where(j_ov, j_row, np.where(i_ov, i_row, -1))
        pre_s = np.where(j_ov, k + 1, k)
        pre_ok = pre_s < end
        pre = np.where(pre_ok, order[np.clip(pre_s, 0, n - 1)], -1)
        fol_s = np.where(i_ov, k - 2, k - 1)
        fol_ok = fol_s >= start
        fol = np.where(fol_ok, order[np.clip(fol_s, 0, n - 1)], -1)
        out[f"{side}Preceding"], out[f"{side}Alongside"], out[f"{side}Following"] = (
            pre, along, fol)
    return out


def highd_tables(table: TrackTable, recording: int, *, location_id: int = 0,
                 month: str = "01.2026", week_day: str = "Mon",
                 start_time: str = "08:00") -> dict[str, pd.DataFrame]:
    """The three highD tables of one recording as DataFrames (unrounded floats)."""
    sub = table.take(table["recording"] == recording)
    if len(sub) == 0:
        raise ValueError(f"recording {recording} has no rows")
    order = np.lexsort((sub["frame"], sub["agent"]))
    sub = sub.take(order)
    markings = table.meta.get("lane_markings", {})
    marks = markings.get(recording, markings.get(int(recording), markings.get(str(recording))))
    if marks is None:
        raise ValueError(f"table meta has no lane_markings for recording {recording}")
    lane_from_index = True
    if isinstance(marks, dict):
        # The highD reader's {"upper": image y, "lower": world y = -image y}: keep its
        # geometry as it is (y0 = 0); its lane column holds highD laneIds, kept as they are.
        lower = np.sort(-np.asarray(marks["lower"], np.float64))
        upper = np.sort(np.asarray(marks.get("upper") or highd_markings(-lower)[0],
                                   np.float64))
        y0 = 0.0
        lane_from_index = False
    else:
        upper, lower, y0 = highd_markings(marks, table.meta.get("num_main_lanes"))
    rate = table.frame_rate

    frame = sub["frame"].astype(np.int64)
    ids = sub["agent"].astype(np.int64)
    frame = frame - min(0, frame.min() - 1)
    ids = ids - min(0, ids.min() - 1)
    length = sub["length"].astype(np.float64)
    width = sub["width"].astype(np.float64)
    xc = sub["x"].astype(np.float64)  # world x: along each row's direction of travel
    h = sub["heading"].astype(np.float64)
    speed = sub["speed"].astype(np.float64)
    accel = sub["accel"].astype(np.float64)
    t = sub["t"].astype(np.float64)
    # Image = (sx * world x, y0 + sy * world y): the inverse of the reader's mirroring.
    d1 = sub["direction"] == 1
    if d1.any() and lane_from_index:
        raise ValueError("rows of drivingDirection 1 need the highD reader's "
                         "{'upper': [...], 'lower': [...]} lane markings (one list per "
                         "carriageway), not one list")
    sx = np.where(d1, -1.0, 1.0)
    sy = np.where(d1, 1.0, -1.0)
    xc_img = sx * xc
    yc_img = y0 + sy * sub["y"].astype(np.float64)

    vx = sx * (speed * np.cos(h))
    vy_img = sy * (speed * np.sin(h))
    ax = sx * (accel * np.cos(h))
    ay_img = central_difference(ids, t, vy_img)

    first_lower = len(upper) + 2
    n_lower = len(lower) - 1
    all_marks = np.r_[upper, lower]
    lane_by_pos = np.searchsorted(all_marks, yc_img) + 1
    lane_sign, lane = sub["lane_sign"], sub["lane"]
    if lane_from_index:
        use = (lane_sign == -1) & (lane >= 0) & (lane < n_lower)
        lane_id = np.where(use, first_lower + (n_lower - 1 - lane), lane_by_pos)
    else:  # the lane column holds highD laneIds where known
        lane_id = np.where((lane_sign != 0) & (lane >= 1), lane, lane_by_pos)
    lane_id = lane_id.astype(np.int64)

    # Neighbours per carriageway, in its direction of travel (world x ahead, "left" the
    # driver's left: laneId - 1 on direction 2, laneId + 1 on direction 1).
    nb = {k: np.full(len(sub), -1, np.int64) for k in _NEIGHBOURS}
    for rows_d, flip in ((np.flatnonzero(~d1), False), (np.flatnonzero(d1), True)):
        if len(rows_d):
            key = (lane_id.max() + 1 - lane_id[rows_d]) if flip else lane_id[rows_d]
            found = _neighbours(frame[rows_d], key, xc[rows_d], length[rows_d])
            for k, r in found.items():
                nb[k][rows_d] = np.where(r >= 0, rows_d[np.maximum(r, 0)], -1)
    pre = nb["preceding"]
    has_pre = pre >= 0
    pj = np.where(has_pre, pre, 0)
    gap = (xc[pj] - 0.5 * length[pj]) - (xc + 0.5 * length)
    dhw = np.where(has_pre, np.maximum(gap, 0.01), 0.0)
    avx = np.abs(vx)
    thw = np.where(has_pre & (avx > 0.01), dhw / np.maximum(avx, 0.01), 0.0)
    closing = np.where(has_pre, avx - np.abs(vx[pj]), 0.0)
    ttc = np.where(has_pre & (closing > 1e-3), dhw / np.maximum(closing, 1e-3), 0.0)
    pre_vx = np.where(has_pre, vx[pj], 0.0)

    x_img = xc_img - 0.5 * length
    y_img = yc_img - 0.5 * width
    section = table.meta.get("section_length_m")
    section = float(section) if section is not None else float((x_img + length).max())
    # Sight distances along the direction of travel: direction 2's front bumper is the
    # box's right edge (+x), direction 1's its left edge.
    ahead = np.where(d1, x_img, section - (x_img + length))
    behind = np.where(d1, section - (x_img + length), x_img)
    tracks = {
        "frame": frame, "id": ids, "x": x_img, "y": y_img, "width": length, "height": width,
        "xVelocity": vx, "yVelocity": vy_img, "xAcceleration": ax, "yAcceleration": ay_img,
        "frontSightDistance": np.maximum(ahead, 0.0),
        "backSightDistance": np.maximum(behind, 0.0),
        "dhw": dhw, "thw": thw, "ttc": ttc, "precedingXVelocity": pre_vx,
    }
    for k in _NEIGHBOURS:
        r = nb[k]
        tracks[f"{k}Id"] = np.where(r >= 0, ids[np.maximum(r, 0)], 0)
    tracks["laneId"] = lane_id
    tracks_df = pd.DataFrame({c: tracks[c] for c in HIGHD_TRACKS_COLUMNS})

    # Per-track meta.
    first, last = track_bounds(ids)
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    tid = ids[starts]
    counts = np.diff(np.r_[starts, len(ids)])
    seg = np.hypot(np.diff(xc, prepend=xc[0]), np.diff(yc_img, prepend=yc_img[0]))
    seg[starts] = 0.0
    lane_change = np.r_[False, lane_id[1:] != lane_id[:-1]]
    lane_change[starts] = False

    def red(fn, v, mask=None, none=-1.0):
        res = np.full(len(starts), none)
        for i, (s, c) in enumerate(zip(starts, counts, strict=True)):
            vv = v[s:s + c] if mask is None else v[s:s + c][mask[s:s + c]]
            if len(vv):
                res[i] = fn(vv)
        return res

    is_truck = np.isin(sub["agent_type"][starts], [int(a) for a in TRUCK_TYPES])
    meta_df = pd.DataFrame({
        "id": tid,
        "width": length[starts],
        "height": width[starts],
        "initialFrame": frame[starts],
        "finalFrame": frame[last[starts]],
        "numFrames": counts,
        "class": np.where(is_truck, "Truck", "Car"),
        "drivingDirection": np.where(d1[starts], 1, 2).astype(np.int64),
        "traveledDistance": np.add.reduceat(seg, starts),
        "minXVelocity": np.minimum.reduceat(vx, starts),
        "maxXVelocity": np.maximum.reduceat(vx, starts),
        "meanXVelocity": np.add.reduceat(vx, starts) / counts,
        "minDHW": red(np.min, dhw, dhw > 0),
        "minTHW": red(np.min, thw, thw > 0),
        "minTTC": red(np.min, ttc, ttc > 0),
        "numLaneChanges": np.add.reduceat(lane_change.astype(np.int64), starts),
    })
    duration = table.meta.get("duration_s")
    if duration is None:
        duration = (frame.max() - frame.min() + 1) / rate
    speed_limit = table.meta.get("speed_limit_mps")
    rec_df = pd.DataFrame([{
        "id": int(recording),
        "frameRate": int(round(rate)),
        "locationId": int(location_id),
        "speedLimit": float(speed_limit) if speed_limit is not None else -1.0,
        "month": month,
        "weekDay": week_day,
        "startTime": start_time,
        "duration": float(duration),
        "totalDrivenDistance": float(meta_df["traveledDistance"].sum()),
        "totalDrivenTime": float(counts.sum() / rate),
        "numVehicles": len(starts),
        "numCars": int((~is_truck).sum()),
        "numTrucks": int(is_truck.sum()),
        "upperLaneMarkings": ";".join(f"{v:.2f}" for v in _r2(upper)),
        "lowerLaneMarkings": ";".join(f"{v:.2f}" for v in _r2(lower)),
    }], columns=list(HIGHD_RECORDING_META_COLUMNS))
    return {"tracks": tracks_df, "tracksMeta": meta_df, "recordingMeta": rec_df}


def _format_rows(df: pd.DataFrame, *, sep: str, decimals: int, header: bool) -> str:
    """Text of `df`: ints as %d, floats with `decimals` places, strings as they are.

    One `%` format per row (about 20x faster than pandas' float_format path). Floats are
    rounded first so that -0.001 prints as 0.00, not -0.00.
    """
    fmts, cols = [], []
    for c in df.columns:
        v = df[c].to_numpy()
        if v.dtype.kind == "f":
            fmts.append(f"%.{decimals}f")
            cols.append((np.round(v.astype(np.float64), decimals) + 0.0).tolist())
        elif v.dtype.kind in "iub":
            fmts.append("%d")
            cols.append(v.astype(np.int64).tolist())
        else:
            fmts.append("%s")
            cols.append([str(x) for x in v])
    fmt = sep.join(fmts)
    lines = [fmt % row for row in zip(*cols, strict=True)]
    if header:
        lines.insert(0, sep.join(str(c) for c in df.columns))
    return "\n".join(lines) + "\n" if lines else ""


def _to_csv(df: pd.DataFrame, path: Path) -> None:
    text = _format_rows(df, sep=",", decimals=2, header=True)
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_highd(table: TrackTable, out_dir: str | Path, *, recording: int | None = None,
                **meta_kw) -> list[Path]:
    """Write NN_tracks.csv, NN_tracksMeta.csv, NN_recordingMeta.csv per recording."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    recs = [recording] if recording is not None else sorted(np.unique(table["recording"]))
    written = []
    for rec in recs:
        dfs = highd_tables(table, int(rec), **meta_kw)
        for name, key in zip(highd_names(int(rec)), ("tracks", "tracksMeta", "recordingMeta"),
                             strict=True):
            _to_csv(dfs[key], out_dir / name)
            written.append(out_dir / name)
    return written


APOLLO_TYPE = {AgentType.CAR: 1, AgentType.TRUCK: 2, AgentType.BUS: 2,
               AgentType.PEDESTRIAN: 3, AgentType.BICYCLE: 4, AgentType.MOTORCYCLE: 4,
               AgentType.UNKNOWN: 5}
TYPICAL_HEIGHT = {AgentType.CAR: 1.5, AgentType.TRUCK: 3.5, AgentType.BUS: 3.2,
                  AgentType.PEDESTRIAN: 1.75, AgentType.BICYCLE: 1.7,
                  AgentType.MOTORCYCLE: 1.5, AgentType.UNKNOWN: 1.5}


def apolloscape_frame(table: TrackTable, recording: int | None = None) -> pd.DataFrame:
    """The ApolloScape rows (10 columns) of one recording, sorted by frame then id."""
    sub = table if recording is None else table.take(table["recording"] == recording)
    order = np.lexsort((sub["agent"], sub["frame"]))
    sub = sub.take(order)
    typ = sub["agent_type"].astype(np.int64)
    lut_type = np.array([APOLLO_TYPE.get(AgentType(i), 5) for i in range(len(AgentType))])
    lut_h = np.array([TYPICAL_HEIGHT.get(AgentType(i), 1.5) for i in range(len(AgentType))])
    typ = np.clip(typ, 0, len(AgentType) - 1)
    heading = (sub["heading"].astype(np.float64) + np.pi) % (2 * np.pi) - np.pi
    return pd.DataFrame({
        "frame_id": sub["frame"].astype(np.int64),
        "object_id": sub["agent"].astype(np.int64),
        "object_type": lut_type[typ],
        "position_x": sub["x"].astype(np.float64),
        "position_y": sub["y"].astype(np.float64),
        "position_z": np.zeros(len(sub)),
        "object_length": sub["length"].astype(np.float64),
        "object_width": sub["width"].astype(np.float64),
        "object_height": lut_h[typ],
        "heading": heading,
    })


def write_apolloscape(table: TrackTable, path: str | Path, *,
                      recording: int | None = None) -> Path:
    """Write one ApolloScape prediction txt (space separated, no header)."""
    path = Path(path)
    text = _format_rows(apolloscape_frame(table, recording), sep=" ", decimals=3,
                        header=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return path
