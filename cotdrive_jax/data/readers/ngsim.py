"""NGSIM US-101 / I-80 raw trajectories (`trajectories-*.txt`, or the CSV export).

Accepted layouts (detected from the first non-blank line):

* the original `trajectories-*.txt`: whitespace-separated, no header, 18 columns
  Vehicle_ID Frame_ID Total_Frames Global_Time Local_X Local_Y Global_X Global_Y
  v_Length v_Width v_Class v_Vel v_Acc Lane_ID Preceding Following Space_Headway
  Time_Headway;
* a CSV (or whitespace) file whose header names those columns (case-insensitive, e.g.
  the data.transportation.gov export's `v_length`), possibly with extra columns
  (`Location`, `O_Zone`, ...). With a `Location` column each location becomes its own
  recording (numbered from `recording` in sorted order of the location names).

Units and axes: feet -> metres (0.3048), 10 Hz (`frame` = Frame_ID, t = Frame_ID / 10).
Local_Y is longitudinal along travel and Local_X lateral, growing to the driver's right.

Reference point: NGSIM's Local_X / Local_Y are the centre of the vehicle's FRONT bumper
(NGSIM data dictionary: "front center of the vehicle"); every other source (highD, SUMO,
ApolloScape, CommonRoad) gives the bounding-box centre. With `reference="centre"` (the
default) positions are moved back by half the length along the direction of travel
(+Local_Y on US-101 and I-80), so that box-centre distances, gaps and neighbour ranks
mean the same for every source: x_w = (Local_Y - v_Length / 2) * 0.3048,
y_w = -Local_X * 0.3048. `reference="front"` keeps NGSIM's front bumper,
x_w = Local_Y * 0.3048 (as CS-LSTM's `.mat` files do: they hold front positions).
Heading comes from the positions
(`derive_kinematics`: the heading rule of `cotdrive_jax.data.tracks`, "Headings", with
no column, since NGSIM has none); speed and acceleration from v_Vel / v_Acc (ft/s,
ft/s^2).
Lane_ID 1 is the leftmost lane and ids grow to the right (lane_sign = +1). Lanes >= 6
on US-101 (6 the auxiliary lane, 7 on-ramp, 8 off-ramp) and I-80's lane 7 (on-ramp) are
kept as they are (CS-LSTM's preprocess_data.m clamps US-101 lanes >= 6 to 6; the
CS-LSTM exporter does not, see cslstm_mat). v_Class 1 motorcycle, 2 auto (CAR),
3 truck; others UNKNOWN. length/width from v_Length / v_Width.

Checks, beyond the shared row checks (`cotdrive_jax.data.validate`):

* duplicate / backwards Frame_ID per vehicle in file order (pass `sort_rows=True` to
  sort each vehicle's rows by frame first, e.g. for an export whose rows are shuffled;
  the backwards-frame error says so; duplicates are still errors);
* a vehicle id reused within one file: a frame gap of more than `reuse_gap` frames with
  a different v_Length is reported as a bad track (the two vehicles are not separated);
* implausible speeds: v_Vel * 0.3048 above `max_speed` (100 m/s) or below 0;
* units / rate for the file as a whole: the median ratio of the speed implied by the
  positions (ft per frame x 10) to v_Vel must be in [0.8, 1.25]; otherwise the file
  is refused, naming positions that look like metres (ratio ~0.30), v_Vel that looks
  like m/s (~3.3) or a frame rate other than 10 Hz.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from cotdrive_jax.data import validate as V
from cotdrive_jax.data.tracks import AgentType, TrackError, TrackTable, derive_kinematics

FT = 0.3048
FRAME_RATE = 10.0
RAW_COLUMNS = ("Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X",
               "Local_Y", "Global_X", "Global_Y", "v_Length", "v_Width", "v_Class", "v_Vel",
               "v_Acc", "Lane_ID", "Preceding", "Following", "Space_Headway",
               "Time_Headway")
REQUIRED = ("Vehicle_ID", "Frame_ID", "Local_X", "Local_Y", "v_Length", "v_Width",
            "v_Class", "v_Vel", "v_Acc", "Lane_ID")
CLASS_TYPES = {1: AgentType.MOTORCYCLE, 2: AgentType.CAR, 3: AgentType.TRUCK}
MIN_SPEED_FOR_UNITS = 5.0  # ft/s; slower pairs are too noisy for the units check
BACKWARDS = "frames not increasing"  # validate.check_frames' message for backwards frames
SORT_HINT = ("; if the file's rows are not in time order (some exports shuffle or group "
             "them), pass sort_rows=True (prepare: --option sort_rows=True) to sort each "
             "vehicle's rows by Frame_ID first")


def _layout(path: Path) -> tuple[bool, bool]:
    """(has_header, whitespace) from the first non-blank line."""
    first = V.sniff_first_line(path)
    has_header = re.search(r"vehicle_id", first, re.IGNORECASE) is not None
    whitespace = "," not in first
    return has_header, whitespace


def read_ngsim(path: str | Path, *, recording: int = 1, skip_bad_tracks: bool = False,
               sort_rows: bool = False, max_speed: float = 100.0, reuse_gap: int = 10,
               check_units: bool = True, reference: str = "centre") -> TrackTable:
    """Read one NGSIM trajectory file into a TrackTable (metres, our frame).

    `reference`: "centre" (default) for box-centre positions, "front" for NGSIM's
    front-bumper positions as stored (see the module docstring).
    """
    if reference not in ("centre", "front"):
        raise ValueError(f"reference must be 'centre' or 'front', got {reference!r}")
    path = Path(path)
    has_header, whitespace = _layout(path)
    tt = V.read_text_table(path, whitespace=whitespace, header=has_header,
                           names=None if has_header else RAW_COLUMNS, required=REQUIRED)
    df = tt.frame
    n = len(df)

    # Recordings: one per Location when the export has that column.
    loc_col = next((c for c in df.columns if str(c).lower() == "location"), None)
    names: dict[int, str] = {}
    if loc_col is not None:
        loc = df[loc_col].astype(str).str.strip().to_numpy()
        uniq, inv = np.unique(loc, return_inverse=True)
        rec = (recording + inv).astype(np.float64)
        names = {recording + i: str(u) for i, u in enumerate(uniq)}
        bad_loc = (tt.bad[loc_col].astype(str).str.strip().to_numpy() if loc_col in tt.bad
                   else np.full(len(tt.bad_lines), ""))
        pos = np.minimum(np.searchsorted(uniq, bad_loc), len(uniq) - 1)
        bad_rec = np.where(uniq[pos] == bad_loc, recording + pos, np.nan)
    else:
        rec = np.full(n, float(recording))
        names = {recording: path.stem}
        bad_rec = np.full(len(tt.bad_lines), float(recording))

    vid_raw = V.as_float(df["Vehicle_ID"])
    vid_raw = np.where(vid_raw == np.round(vid_raw), vid_raw, np.nan)
    keys = V.track_key(rec, vid_raw)
    lines = tt.lines
    if sort_rows:
        order = np.lexsort((V.as_float(df["Frame_ID"]), keys))
        df = df.iloc[order].reset_index(drop=True)
        rec, keys, lines = rec[order], keys[order], lines[order]
    problems = V.Problems(path, keys, lines)
    bad_keys = V.bad_line_keys(tt, bad_rec, "Vehicle_ID")
    if loc_col is not None and len(bad_keys):
        # A cut line may have lost its Location: drop that vehicle id in every location.
        ids = V.as_float(tt.bad["Vehicle_ID"]) if "Vehicle_ID" in tt.bad else bad_rec * np.nan
        unknown = np.isnan(bad_rec) & np.isfinite(ids) & (ids == np.round(ids))
        recs = np.asarray(sorted(names), np.float64)
        extra = V.track_key(np.repeat(recs[None, :], unknown.sum(), 0).ravel(),
                            np.repeat(ids[unknown], len(recs)))
        bad_keys = np.r_[bad_keys[~unknown], extra]
    V.flag_bad_lines(problems, tt, bad_keys)
    num = V.numeric_columns(problems, df, REQUIRED,
                            integer=("Vehicle_ID", "Frame_ID", "Lane_ID", "v_Class"))
    speed_ms = num["v_Vel"] * FT
    problems.flag(speed_ms > max_speed, "v_Vel",
                  f"implausible speed above {max_speed:g} m/s after feet -> metres (is "
                  f"v_Vel in ft/s?)", detail=lambda i: f"{num['v_Vel'][i]:g} ft/s = "
                  f"{speed_ms[i]:.1f} m/s")
    problems.flag(speed_ms < 0, "v_Vel", "negative speed",
                  detail=lambda i: f"{num['v_Vel'][i]:g} ft/s")
    frame = num["Frame_ID"]
    n_issues = len(problems.issues)
    V.check_frames(problems, keys, frame, "Frame_ID", agent=num["Vehicle_ID"])
    if not sort_rows:
        for issue in problems.issues[n_issues:]:
            if issue.message.startswith(BACKWARDS):
                issue.message += SORT_HINT

    # Reused vehicle ids: a gap in frames together with a different vehicle length.
    order = np.argsort(keys, kind="stable")
    k, f, ln = keys[order], frame[order], num["v_Length"][order]
    same = (k[1:] == k[:-1]) & (k[1:] != V.NO_TRACK)
    reused = same & (f[1:] - f[:-1] > reuse_gap) & (np.abs(ln[1:] - ln[:-1]) > 1e-3)
    mask = np.zeros(n, bool)
    mask[order[1:][reused]] = True
    prev = np.zeros(n, np.int64)
    prev[order[1:]] = order[:-1]
    problems.flag(mask, "Vehicle_ID",
                  "vehicle id reused for a second vehicle (frame gap and a different "
                  "v_Length)", detail=lambda i: f"id {num['Vehicle_ID'][i]:g}: frame "
                  f"{frame[prev[i]]:g} -> {frame[i]:g}, v_Length {num['v_Length'][prev[i]]:g}"
                  f" -> {num['v_Length'][i]:g}")

    keep, report = problems.resolve(skip_bad_tracks)
    idx = np.flatnonzero(keep)
    order = np.lexsort((frame[idx], keys[idx]))
    idx = idx[order]

    cols = {
        "recording": rec[idx].astype(np.int32),
        "agent": num["Vehicle_ID"][idx].astype(np.int64),
        "frame": frame[idx].astype(np.int64),
        "t": frame[idx] / FRAME_RATE,
        "x": (num["Local_Y"][idx] - (0.5 * num["v_Length"][idx] if reference == "centre"
                                     else 0.0)) * FT,
        "y": -num["Local_X"][idx] * FT,
    }
    kin = derive_kinematics(cols["recording"], cols["agent"], cols["t"], cols["x"],
                            cols["y"])
    cls = num["v_Class"][idx]
    types = np.zeros(len(idx), np.int8)
    for c, t in CLASS_TYPES.items():
        types[cls == c] = int(t)
    cols.update(
        heading=kin["heading"], speed=speed_ms[idx], accel=num["v_Acc"][idx] * FT,
        lane=num["Lane_ID"][idx].astype(np.int32),
        lane_sign=np.ones(len(idx), np.int8), agent_type=types,
        length=num["v_Length"][idx] * FT, width=num["v_Width"][idx] * FT)
    meta = {"source": "ngsim", "frame_rate": FRAME_RATE,
            "files": {r: str(path) for r in names}, "recording_names": names,
            "units_converted": "feet -> metres (0.3048)",
            "position_reference": "box centre" if reference == "centre" else "front bumper",
            **report}
    table = TrackTable(cols, meta)

    if check_units and len(idx):
        lx, ly = num["Local_X"][idx], num["Local_Y"][idx]
        ratio, npairs = V.speed_ratio(keys[idx], frame[idx], lx, ly, num["v_Vel"][idx],
                                      FRAME_RATE, min_speed=MIN_SPEED_FOR_UNITS)
        if not V.ratio_ok(ratio):
            row = int(lines[idx].min())
            base = (f"positions and v_Vel disagree: speed from Local_X/Local_Y "
                    f"differences at 10 Hz is {ratio:.3g} x v_Vel over {npairs} moving "
                    f"frame pairs; ")
            if abs(ratio / FT - 1) < 0.15:
                raise TrackError(base + "Local_X/Local_Y look like metres, not feet",
                                 path=path, row=row, column="Local_Y")
            if abs(ratio * FT - 1) < 0.15:
                raise TrackError(base + "v_Vel looks like m/s, not ft/s", path=path,
                                 row=row, column="v_Vel")
            raise TrackError(base + f"wrong units, or frames not at 10 Hz (positions "
                             f"imply about {FRAME_RATE / ratio:.3g} Hz)", path=path,
                             row=row, column="Frame_ID")
    return table
