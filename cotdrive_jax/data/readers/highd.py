"""highD v1.0 reader: `NN_tracks.csv` + `NN_tracksMeta.csv` + `NN_recordingMeta.csv`.

Source conventions (highD format description, v1.0):

* `x`, `y` in tracks.csv are the UPPER-LEFT corner of the bounding box in image-like
  coordinates (metres) with y pointing DOWN; `width` is the box extent along x (the
  vehicle's length), `height` along y (its width). Centre = corner + size / 2.
* `drivingDirection` (tracksMeta) 1 = upper carriageway, moving towards -x;
  2 = lower carriageway, moving towards +x.
* `laneId` is numbered from the top of the image down (lane markings have ids too, so
  the lanes of a 2+2 road are 2, 3 and 5, 6).
* `frameRate` comes from recordingMeta (25 Hz for real highD; our SUMO export uses 10).

Normalised to the TrackTable frame (travel along +x, +y to the driver's left):

* direction 2: x_w = x_c, y_w = -y_c; direction 1: x_w = -x_c, y_w = y_c. Velocities and
  accelerations are mirrored the same way; speed = |v|, heading = atan2(v_w) through
  the heading rule of `cotdrive_jax.data.tracks` ("Headings": the velocity's direction
  where it agrees with the path, a standing vehicle keeps its last moving heading),
  accel = a_w projected on the heading (signed).
* `lane` keeps the raw laneId; `lane_sign` is +1 for direction 2 (a larger id is further
  to the driver's right) and -1 for direction 1 (a larger id is further LEFT).
* `length` = width column, `width` = height column; class Car/Truck/Bus/Motorcycle ->
  AgentType (anything else UNKNOWN). `agent` = highD id, `recording` = recordingMeta id,
  `t` = frame / frameRate.

Lane markings: `meta["lane_markings"][recording] = {"upper": [...], "lower": [...]}`.
"upper" lists the upper carriageway's lines (drivingDirection 1, rows with lane_sign -1)
as world y = image y; "lower" the lower carriageway's lines (drivingDirection 2,
lane_sign +1) as world y = -image y. Each list is ascending in world y, i.e. from the
driver's right edge to the left edge of that carriageway, in the same world frame as
that direction's tracks. (Both directions share the world x axis only up to the mirror:
a plot draws each direction's lines as horizontal lines y = const.)

Checks: the row checks of `cotdrive_jax.data.validate`, tracksMeta rows with an
unreadable id or a wrong field count (reported at their tracksMeta line; with
`skip_bad_tracks` their tracks are skipped), tracks without a tracksMeta row,
drivingDirection not 1/2, non-positive box sizes, and the frame rate: the median
ratio of (centre displacement x frameRate) to the stored speed must lie in
[0.8, 1.25], else a `TrackError` names recordingMeta's `frameRate` and the rate the
positions imply.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from cotdrive_jax.data import validate as V
from cotdrive_jax.data.tracks import AgentType, TrackError, TrackTable, motion_heading

TRACK_COLUMNS = ("frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity",
                 "xAcceleration", "yAcceleration", "laneId")
META_COLUMNS = ("id", "class", "drivingDirection")
RECORDING_COLUMNS = ("id", "frameRate")
CLASS_TYPES = {"car": AgentType.CAR, "truck": AgentType.TRUCK, "bus": AgentType.BUS,
               "motorcycle": AgentType.MOTORCYCLE, "motorbike": AgentType.MOTORCYCLE,
               "van": AgentType.CAR}
_NAME = re.compile(r"^(?P<prefix>.*?)(?P<kind>tracks|tracksMeta|recordingMeta)\.csv$")
MIN_SPEED_FOR_RATE = 1.0  # m/s; slower pairs are too noisy for the frame-rate check


def highd_paths(path: str | Path) -> tuple[Path, Path, Path]:
    """(tracks, tracksMeta, recordingMeta) paths for any one of the three files."""
    path = Path(path)
    m = _NAME.match(path.name)
    if m is None:
        raise TrackError("not a highD file (expected NN_tracks.csv, NN_tracksMeta.csv or "
                         "NN_recordingMeta.csv)", path=path)
    pre = m.group("prefix")
    out = tuple(path.with_name(f"{pre}{k}.csv") for k in ("tracks", "tracksMeta",
                                                          "recordingMeta"))
    for p in out:
        if not p.exists():
            raise TrackError(f"highD recording is missing its file {p.name}", path=p)
    return out  # type: ignore[return-value]


def _parse_markings(value, path, line, column, sign: float) -> list[float]:
    text = "" if value is None else str(value).strip()
    if text in ("", "nan", "None"):
        return []
    try:
        vals = [float(v) for v in text.split(";") if v.strip()]
    except ValueError as e:
        raise TrackError(f"lane markings must be ';'-separated numbers, got {text!r}",
                         path=path, row=line, column=column) from e
    if not all(np.isfinite(vals)):
        raise TrackError(f"non-finite lane marking in {text!r}", path=path, row=line,
                         column=column)
    return sorted(sign * v for v in vals)


def _read_recording_meta(path: Path) -> tuple[int, float, dict, int]:
    tt = V.read_text_table(path, whitespace=False, header=True, required=RECORDING_COLUMNS)
    if len(tt.bad_lines):
        raise TrackError(f"line has {tt.bad_nfields[0]} fields, expected {len(tt.names)}",
                         path=path, row=int(tt.bad_lines[0]))
    line = int(tt.lines[0])
    row = tt.frame.iloc[0]
    try:
        rec = float(row["id"])
        rate = float(row["frameRate"])
    except (TypeError, ValueError) as e:
        raise TrackError(f"id and frameRate must be numbers: {e}", path=path, row=line,
                         column="frameRate") from e
    if not np.isfinite(rec) or rec != round(rec):
        raise TrackError(f"recording id must be an integer, got {row['id']!r}", path=path,
                         row=line, column="id")
    if not (np.isfinite(rate) and rate > 0):
        raise TrackError(f"frameRate must be a positive number, got {row['frameRate']!r}",
                         path=path, row=line, column="frameRate")
    markings = {}
    cols = {c.lower(): c for c in tt.frame.columns}
    for key, col, sign in (("upper", "upperlanemarkings", 1.0),
                           ("lower", "lowerlanemarkings", -1.0)):
        if col in cols:
            markings[key] = _parse_markings(row[cols[col]], path, line, cols[col], sign)
    return int(rec), rate, markings, line


def _check_meta_ids(mt: V.TextTable, m_id: np.ndarray, ok: np.ndarray, rec: int,
                    skip_bad_tracks: bool) -> list[str]:
    """tracksMeta rows whose id is unreadable, and lines with a wrong field count.

    Such a row joins no track, so without this its tracks would be reported as missing
    from tracksMeta, pointing at tracks.csv. Raises naming the tracksMeta line and
    column; with `skip_bad_tracks` returns the messages (the tracks are then skipped as
    having no meta row).
    """
    if ok.all() and len(mt.bad_lines) == 0:
        return []
    raw = mt.frame["id"].astype(str).to_numpy()
    mp = V.Problems(mt.path, V.track_key(np.full(len(m_id), rec), np.where(ok, m_id, np.nan)),
                    mt.lines)
    mp.flag(~ok, "id", "track id must be an integer", detail=lambda i: f"got {raw[i]!r}")
    V.flag_bad_lines(mp, mt, V.bad_line_keys(mt, rec, "id"))
    if not skip_bad_tracks:
        raise mp.first_error()
    return mp.messages()


def read_highd(path: str | Path, *, skip_bad_tracks: bool = False,
               check_frame_rate: bool = True) -> TrackTable:
    """Read one highD recording (give any of its three files) into a TrackTable."""
    tracks_path, meta_path, rec_path = highd_paths(path)
    rec, rate, markings, rec_line = _read_recording_meta(rec_path)

    # tracksMeta: id -> class, drivingDirection (with its line for messages).
    mt = V.read_text_table(meta_path, whitespace=False, header=True, required=META_COLUMNS)
    m_id = V.as_float(mt.frame["id"])
    ok = np.isfinite(m_id) & (m_id == np.round(m_id))
    meta_reasons = _check_meta_ids(mt, m_id, ok, rec, skip_bad_tracks)
    order = np.flatnonzero(ok)[np.argsort(m_id[ok], kind="stable")]
    meta_ids = m_id[order].astype(np.int64)
    meta_dir = V.as_float(mt.frame["drivingDirection"])[order]
    meta_cls = mt.frame["class"].astype(str).str.strip().str.lower().to_numpy()[order]
    meta_lines = mt.lines[order]
    same = meta_ids[1:] == meta_ids[:-1]
    meta_dup = np.r_[same, False] | np.r_[False, same]

    # tracks.csv
    tt = V.read_text_table(tracks_path, whitespace=False, header=True,
                           required=TRACK_COLUMNS)
    n = len(tt.frame)
    agent_raw = V.as_float(tt.frame["id"])
    agent_raw = np.where(agent_raw == np.round(agent_raw), agent_raw, np.nan)
    keys = V.track_key(np.full(n, rec), agent_raw)
    problems = V.Problems(tracks_path, keys, tt.lines)
    V.flag_bad_lines(problems, tt, V.bad_line_keys(tt, rec, "id"))
    num = V.numeric_columns(problems, tt.frame, TRACK_COLUMNS,
                            integer=("frame", "id", "laneId"))
    problems.flag((num["width"] <= 0) | (num["height"] <= 0), "width",
                  "non-positive bounding box size")

    # Join tracksMeta.
    agent = num["id"]
    found, pos = V.lookup(meta_ids, agent)
    problems.flag(np.isfinite(agent) & ~found, "id",
                  f"track id has no row in {meta_path.name}",
                  detail=lambda i: f"id {agent[i]:g}")

    def take(a, fill):
        return np.where(found, a[pos], fill) if len(a) else np.full(n, fill)

    direction = take(meta_dir, np.nan)
    mlines = take(meta_lines, 0)
    cls = take(meta_cls, "")
    problems.flag(found & take(meta_dup, False), "id", "id appears more than once",
                  path=meta_path, lines=mlines)
    problems.flag(found & ~np.isin(direction, (1, 2)), "drivingDirection",
                  "drivingDirection must be 1 or 2", path=meta_path, lines=mlines,
                  detail=lambda i: f"got {direction[i]:g}")
    V.check_frames(problems, keys, num["frame"], "frame", agent=agent)

    keep, report = problems.resolve(skip_bad_tracks)
    # The tracks of bad tracksMeta rows were skipped above (no meta row): their reasons
    # come first, without counting those tracks twice.
    report = V.merge_reports([{"skipped_track_reasons": meta_reasons}, report])
    idx = np.flatnonzero(keep)
    idx = idx[np.lexsort((num["frame"][idx], keys[idx]))]  # track order, for headings
    cls = cls[idx]

    d1 = direction[idx] == 1
    sx = np.where(d1, -1.0, 1.0)
    sy = np.where(d1, 1.0, -1.0)
    w, h = num["width"][idx], num["height"][idx]
    xc = num["x"][idx] + 0.5 * w
    yc = num["y"][idx] + 0.5 * h
    vx, vy = sx * num["xVelocity"][idx], sy * num["yVelocity"][idx]
    ax, ay = sx * num["xAcceleration"][idx], sy * num["yAcceleration"][idx]
    speed = np.hypot(vx, vy)
    # The velocity's direction is the file's heading column, through the heading rule
    # (tracks.motion_heading): a standing vehicle (v = 0) keeps its last moving heading
    # instead of atan2(0, -0) = pi on the mirrored carriageway.
    heading, _ = motion_heading(keys[idx], num["frame"][idx] / rate, sx * xc, sy * yc,
                                column=np.where(speed > 0, np.arctan2(vy, vx), np.nan))
    accel = ax * np.cos(heading) + ay * np.sin(heading)
    types = np.zeros(len(idx), np.int8)
    for name, t in CLASS_TYPES.items():
        types[cls == name] = int(t)
    cols = {
        "recording": np.full(len(idx), rec, np.int32),
        "agent": agent[idx].astype(np.int64),
        "frame": num["frame"][idx].astype(np.int64),
        "t": num["frame"][idx] / rate,
        "x": sx * xc, "y": sy * yc,
        "heading": heading, "speed": speed, "accel": accel,
        "lane": num["laneId"][idx].astype(np.int32),
        "lane_sign": np.where(d1, -1, 1).astype(np.int8),
        "agent_type": types,
        "length": w, "width": h,
        # The carriageways are mirrored onto one direction: keep them apart for neighbours.
        "direction": direction[idx].astype(np.int8),
    }
    meta = {"source": "highd", "frame_rate": rate, "files": {rec: str(tracks_path)},
            "recording_names": {rec: tracks_path.name.removesuffix("_tracks.csv")},
            "lane_markings": {rec: markings} if markings else {}, **report}
    table = TrackTable(cols, meta).sorted()

    if check_frame_rate and len(table):
        ratio, npairs = V.speed_ratio(table.track_keys(), table["frame"], table["x"],
                                      table["y"], table["speed"], rate,
                                      min_speed=MIN_SPEED_FOR_RATE)
        if not V.ratio_ok(ratio):
            raise TrackError(
                f"frameRate {rate:g} Hz disagrees with the tracks: centre displacement x "
                f"frameRate is {ratio:.3g} x the stored speed over {npairs} moving frame "
                f"pairs (positions imply about {rate / ratio:.3g} Hz); wrong frameRate or "
                f"wrong velocity units?", path=rec_path, row=rec_line, column="frameRate")
    return table
