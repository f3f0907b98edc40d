"""CS-LSTM `.mat` files (TrainSet.mat / ValSet.mat / TestSet.mat): import and export.

The format is the one written by `preprocess_data.m` of nachiket92/conv-social-pooling
and read by its `utils.ngsimDataset` (also used by STDAN, HLTP and others):

* `traj`: one row per sample, 47 columns: [datasetId, vehicleId, frameNumber, localX,
  localY, laneId, lateralManeuver (1 keep, 2 left, 3 right), longitudinalManeuver
  (1 normal, 2 braking), then 39 grid cells of neighbour vehicle ids, 0 = empty]. The
  grid is 13 longitudinal cells of 15 ft times 3 lanes: cells 1-13 the left lane
  (lane - 1), 14-26 the same lane, 27-39 the right lane (lane + 1); cell =
  base + round((dy + 90) / 15) for |dy| < 90 ft, dy = neighbour localY - own localY.
* `tracks`: a cell array (num_datasets x max_vehicle_id); `tracks{ds, veh}` is the
  3 x T matrix [frame; localX; localY] of that vehicle's whole track, empty where the
  vehicle is absent (or in another split). Loaders index `T[dsId-1][vehId-1]`.
* Units: feet, 10 Hz frames. localY is longitudinal (along travel), localX lateral,
  growing to the driver's right; lane ids grow to the right.

Import (`read_cslstm_mat`) -> TrackTable in metres in our frame: x_w = localY * 0.3048,
y_w = -localX * 0.3048, `recording` = datasetId, `agent` = vehicleId, lane from traj
column 6 with lane_sign +1 (rows that appear only in `tracks` -- the first 3 s and the
last frames of each track, which preprocess_data.m drops from `traj` -- have lane -1,
lane_sign 0), heading/speed/accel derived from positions. Positions come from `tracks`
of every file read (a vehicle is in exactly one split) and are kept as stored: the
files carry no vehicle lengths, and those made by preprocess_data.m from NGSIM hold
NGSIM's FRONT-bumper Local_X/Local_Y (our NGSIM reader moves to the box centre by
default; files written by our exporter hold whatever the exported table had, box
centres for every reader's default). The published split is the table's `split`
column (index into `cotdrive_jax.data.tasks.SPLITS`: 0 TrainSet.mat, 1 ValSet.mat,
2 TestSet.mat; -1 for rows from a file of another name), so windows keep it. The file's
own lateral label is the table's `lat_label` column (index into
`cotdrive_jax.data.tasks.LATERAL`: traj column 7's 1 keep, 2 left, 3 right -> 0, 1, 2;
-1 for rows only in `tracks`), so windows centred on a `traj` row take the published
label instead of recomputing it from lanes. The `traj` samples are in
`meta["cslstm_samples"][split name]` (arrays recording, agent,
frame, lat, lon -- and grid with `keep_grid=True` -- one per `traj` row). When
`cslstm_ids.json` (written by the exporter) lies beside the files, ids, lanes and the
direction group are mapped back to the original recording / agent / lane / lane_sign /
direction (disable with `use_id_map=False`; without the map every row has direction
0). Error rows: for `traj` the 1-based matrix row, for `tracks` the 1-based sample
(matrix column) of the named cell.

Units check (`check_units=True`): per file, the median speed of the moving `tracks`
samples (position differences over frames at 10 Hz; standing samples below 1 ft/s left
out) must lie in `SPEED_RANGE_FTPS` (15-150 ft/s, 10-100 mph: NGSIM's congested
US-101/I-80 to highD's fastest). Positions in metres (an NGSIM median of ~10 m/s
reads as ~10 ft/s), frames at 25 Hz of slow traffic (speeds read 2.5x too low) or at
5 Hz of fast traffic (2x too high) fall outside and raise a `TrackError` naming the
file and the variable `tracks` (pass `check_units=False` to read anyway); files with
fewer than 10 moving pairs are not checked. A heuristic: fast traffic in metres
(highD's ~30 m/s reads as 30 ft/s) cannot be told from slow traffic in feet.

Export (`export_cslstm_mat`) writes the three files from any TrackTable:

1. Rate: `cotdrive_jax.data.resample.resample(table, 10.0)`, the task pipeline's own
   resampling, so a .mat export and our windows see the same 10 Hz points: 10 Hz tables
   are used as they are (frame numbers kept), integer multiples (20 Hz) keep every k-th
   frame, others (25 Hz highD) are linearly interpolated onto t = k / 10 within each
   track, grid points inside a gap of more than 1.5 source frames dropped; frame = k.
   Lane, lane_sign and direction come from the EARLIER bracketing sample (resample.py's
   rule; this exporter used the nearer one before: a lane change now shows at the first
   10 Hz point at or after the source sample where the new lane id appears, never
   before it). Slower tables (5 Hz, 2 Hz) are refused -- upsampling would invent motion.
2. Axes and units: localX = -y / 0.3048, localY = x / 0.3048 (feet).
3. Ids: datasetId = recording when every recording id is in 1..1000, else recordings
   are numbered 1..R in ascending order. vehicleId = agent when every agent id is in
   1..100000, else each recording's agents are numbered 1..n in ascending order.
4. Lanes: larger exported id = further right. lane_sign +1 lanes are kept; lane_sign -1
   lanes are mirrored within their recording (lmin + lmax - lane), and shifted above
   the recording's lane_sign +1 lanes (max + 2) if the two ranges would touch, so no
   lane of one carriageway is "adjacent" to the other's; if a recording's known lanes
   would include ids < 1 they are all shifted to start at 1. Unknown lanes (lane_sign 0)
   are first inferred where the table knows other lanes (`infer_lanes=True`, default;
   `infer_lanes_from_bands`): each unknown row takes the lane of the nearest lane band
   centre (median lateral position of the known rows of that lane) of its recording,
   direction and track's lane_sign, unless it lies more than 0.75 lane spacing from
   every centre. That gives the rows of a CS-LSTM import that are only in `tracks` (the
   first 3 s and last frame of every track: the file has no lane for them) their lanes
   back, so they count again in the labels' +-40-frame look-up and in the neighbour grid.
   Rows still unknown are exported as 0: they never change lane (lateral label keep)
   and have no grid neighbours nor appear in others' grids.
5. Labels and grid exactly as preprocess_data.m (`published_labels=True`, the default,
   keeps the table's own lateral label where `lat_label` >= 0 -- a CS-LSTM import's
   `traj` rows -- instead of recomputing it): lateral from the lane at track index
   ind+40 / ind / ind-40 (clamped to the track), ">" = right (3) before "<" = left
   (2); longitudinal vHist = (Y(ind)-Y(lb))/(ind-lb), lb = max(1, ind-30), vFut =
   (Y(ub)-Y(ind))/(ub-ind), ub = min(end, ind+50), braking (2) when vFut/vHist < 0.8,
   normal (1) when ub == ind or lb == ind or the ratio is NaN. Neighbours: all vehicles
   at the same dataset and frame (over every split, as in the .m file); when two fall
   in one cell the larger vehicle id wins (the .m file's last-write in traj order).
6. Splits by vehicle within each recording: `split="auto"` (default) keeps the table's
   published split where every row has one (a CS-LSTM import re-exports its own
   TrainSet/ValSet/TestSet), else acts as `split="random"`, which uses
   `cotdrive_jax.data.splits.assign_splits(recording, agent, seed, fractions)` on the
   original ids; `split="table"` demands the published split; `split="id_threshold"`
   reproduces preprocess_data.m (vehicleId <=
   round(f0 * max id) train, <= round((f0 + f1) * max id) val, else test).
7. Rows kept in `traj` as preprocess_data.m filters them: the vehicle's track has at
   least 31 samples, its 31st frame <= t (3 s of history) and its last frame > t + 1.
   Nothing else is filtered (ids are made to fit by step 3).
8. Files: TrainSet.mat, ValSet.mat, TestSet.mat (scipy.io, MATLAB v5 format, float64 --
   the .m file saves single; loaders accept both) and `cslstm_ids.json` with the id,
   lane, direction (e.g. highD's carriageway) and split mapping, written together into
   `out_dir` via
   `cotdrive_jax.io_utils.atomic_dir` (`out_dir` must not hold other files).

Re-export of an import (export(read(export(table))) with the same seed) reproduces
`traj` exactly for tables whose tracks-only rows sit inside their lane bands (the
tests' synthetic platoon and highD carriageways): ids, frames, positions, laneId,
both labels, the grid. The lateral labels of the `traj` rows always survive (they are
published), the longitudinal ones depend on positions only, and laneId survives as the
lanes are in `traj` (unless a lane that only tracks-only rows use changes a recording's
lane range, which the mirroring of lane_sign -1 ids and the shift to 1 depend on). What
can still differ is the grid: a tracks-only row whose lateral position is nearer another
lane's band centre than its own (a vehicle mid lane change in its first 3 s, where the
source's lane line is not the midpoint of the two band centres) is inferred into the
wrong lane and shows up in a wrong grid cell of its neighbours (SUMO highway, 1 min:
2 of 9051 `traj` rows' grids), and a lane only tracks-only rows use (no band) stays
unknown, so those rows are missing from grids.

CLI: `python -m cotdrive_jax.data.readers.cslstm_mat export --source KIND --path P
--out DIR --seed S [--fractions 0.7 0.1 0.2] [--split random|id_threshold]
[--skip-bad-tracks] [--option key=value ...]`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cotdrive_jax import config_loader
from cotdrive_jax.data import validate as V
from cotdrive_jax.data.resample import resample
from cotdrive_jax.data.splits import DEFAULT_FRACTIONS, assign_splits
from cotdrive_jax.data.tasks import SPLITS
from cotdrive_jax.data.tracks import TrackError, TrackTable, derive_kinematics, track_bounds
from cotdrive_jax.io_utils import OUTPUT_MARKER, atomic_dir

FT = 0.3048
RATE = 10.0
SPLIT_FILES = {"train": "TrainSet.mat", "val": "ValSet.mat", "test": "TestSet.mat"}
ID_MAP = "cslstm_ids.json"
TRAJ_COLUMNS = (["datasetId", "vehicleId", "frameNumber", "localX", "localY", "laneId",
                 "lateralManeuver", "longitudinalManeuver"]
                + [f"grid{i}" for i in range(1, 40)])
LAT_WINDOW = 40  # frames either side for the lateral label
LON_HIST, LON_FUT = 30, 50  # frames for vHist / vFut
BRAKE_RATIO = 0.8
GRID_RANGE, CELL = 90.0, 15.0  # feet
MIN_HISTORY = 30  # the 31st frame of the track must be <= t
MAX_DATASET_ID, MAX_VEHICLE_ID = 1000, 100000
# Units / time-step plausibility of the stored tracks: median speed of the moving
# samples (position differences, frames at 10 Hz), in feet per second.
SPEED_RANGE_FTPS = (15.0, 150.0)
MOVING_FTPS = 1.0  # samples slower than this (standing vehicles) are left out
MIN_PAIRS_FOR_UNITS = 10
assert tuple(SPLIT_FILES) == SPLITS  # the `split` column indexes tasks.SPLITS


# ========================================================================= import


def _split_name(path: Path) -> str:
    for name, fname in SPLIT_FILES.items():
        if path.name.lower() == fname.lower():
            return name
    return path.stem


def _mat_files(path: Path) -> list[Path]:
    if path.is_dir():
        std = [path / f for f in SPLIT_FILES.values() if (path / f).exists()]
        files = std or sorted(path.glob("*.mat"))
        if not files:
            raise TrackError("no .mat files (TrainSet.mat / ValSet.mat / TestSet.mat) in "
                             "the directory", path=path)
        return files
    if not path.exists():
        raise TrackError("no such file", path=path)
    return [path]


def _loadmat(path: Path) -> dict:
    import scipy.io as sio

    if path.stat().st_size == 0:
        raise TrackError("empty file (no data)", path=path, row=1)
    try:
        return sio.loadmat(str(path))
    except NotImplementedError as e:
        raise TrackError("MATLAB v7.3 (HDF5) .mat files are not supported; re-save with "
                         "save(..., '-v7')", path=path) from e
    except Exception as e:  # scipy raises ValueError/TypeError/MatReadError on junk
        raise TrackError(f"not a readable .mat file: {type(e).__name__}: {e}",
                         path=path) from e


def _read_one(path: Path, skip_bad_tracks: bool,
              check_units: bool = True) -> tuple[dict, dict, dict]:
    """Rows of tracks{} and of traj for one file: (track rows, traj rows, report)."""
    m = _loadmat(path)
    for need in ("traj", "tracks"):
        if need not in m:
            have = sorted(k for k in m if not k.startswith("__"))
            raise TrackError(f"missing variable {need!r} (the file has {have})", path=path,
                             column=need)
    traj = np.asarray(m["traj"])
    if traj.size == 0:
        traj = np.zeros((0, 47))
    if traj.ndim != 2 or traj.shape[1] < 8 or not np.issubdtype(traj.dtype, np.number):
        raise TrackError(f"traj must be a numeric matrix with at least 8 columns, got "
                         f"shape {traj.shape} dtype {traj.dtype}", path=path, column="traj")
    traj = traj.astype(np.float64)
    cells = np.asarray(m["tracks"])
    if cells.dtype != object:
        if cells.size == 0:
            cells = np.empty((0, 0), object)
        else:
            raise TrackError(f"tracks must be a cell array, got {cells.dtype}", path=path,
                             column="tracks")
    if cells.ndim != 2:
        cells = cells.reshape(1, -1)

    # tracks{} -> rows; one Python step per vehicle cell (not per row).
    ds_l, veh_l, mats = [], [], []
    for (i, j), c in np.ndenumerate(cells):
        a = np.asarray(c)
        if a.size == 0:
            continue
        if a.ndim != 2 or a.shape[0] < 3 or not np.issubdtype(a.dtype, np.number):
            raise TrackError(f"tracks{{{i + 1},{j + 1}}} must be a 3 x T numeric matrix, got "
                             f"shape {a.shape}", path=path, column=f"tracks{{{i + 1},{j + 1}}}")
        ds_l.append(i + 1)
        veh_l.append(j + 1)
        mats.append(a[:3].astype(np.float64))
    lens = np.array([a.shape[1] for a in mats], np.int64)
    cat = np.concatenate(mats, axis=1) if mats else np.zeros((3, 0))
    tr = {"ds": np.repeat(np.asarray(ds_l, np.float64), lens),
          "veh": np.repeat(np.asarray(veh_l, np.float64), lens),
          "frame": cat[0], "localX": cat[1], "localY": cat[2],
          "sample": np.arange(len(cat[0])) - np.repeat(np.r_[0, np.cumsum(lens)][:-1],
                                                       lens) + 1}
    tkeys = V.track_key(tr["ds"], tr["veh"])
    tp = V.Problems(path, tkeys, tr["sample"])

    def cell_name(i: int) -> str:
        return f"tracks{{{tr['ds'][i]:g},{tr['veh'][i]:g}}}"

    for c in ("frame", "localX", "localY"):
        tp.flag(~np.isfinite(tr[c]), c, "non-finite value",
                detail=lambda i: f"in {cell_name(i)}")
    fr = tr["frame"]
    tp.flag(np.isfinite(fr) & (fr != np.round(fr)), "frame", "frame not an integer",
            detail=lambda i: f"in {cell_name(i)}")
    V.check_frames(tp, tkeys, fr, "frame", agent=tr["veh"])

    # traj rows.
    tj = {name: traj[:, k] for k, name in enumerate(TRAJ_COLUMNS[:8])}
    grid = traj[:, 8:47]
    jkeys = V.track_key(np.where(tj["datasetId"] >= 1, tj["datasetId"], np.nan),
                        np.where(tj["vehicleId"] >= 1, tj["vehicleId"], np.nan))
    rows = np.arange(1, len(traj) + 1)
    jp = V.Problems(path, jkeys, rows)
    for k, c in enumerate(TRAJ_COLUMNS[:8]):
        v = traj[:, k]
        jp.flag(~np.isfinite(v), c, "non-finite value in traj")
        if c in ("datasetId", "vehicleId", "frameNumber"):
            jp.flag(np.isfinite(v) & ((v != np.round(v)) | (v < (1 if c != "frameNumber"
                                                                 else -math.inf))),
                    c, "must be a positive integer" if c != "frameNumber"
                    else "must be an integer", detail=lambda i, v=v: f"got {v[i]:g}")
    jp.flag(~np.isin(tj["lateralManeuver"], (1, 2, 3)) & np.isfinite(tj["lateralManeuver"]),
            "lateralManeuver", "must be 1, 2 or 3")
    jp.flag(~np.isin(tj["longitudinalManeuver"], (1, 2))
            & np.isfinite(tj["longitudinalManeuver"]), "longitudinalManeuver",
            "must be 1 or 2")
    # Each traj row must find its frame in its vehicle's track.
    okt = np.isfinite(fr)
    tk = np.c_[tkeys[okt], fr[okt]]
    order = np.lexsort((tk[:, 1], tk[:, 0]))
    tk = tk[order]
    jk = np.c_[jkeys, tj["frameNumber"]]
    pos = _search_pairs(tk, jk)
    found = (pos >= 0)
    jp.flag((jkeys != V.NO_TRACK) & np.isfinite(tj["frameNumber"]) & ~found, "frameNumber",
            "traj row has no matching frame in its tracks{ds,veh} cell",
            detail=lambda i: f"dataset {tj['datasetId'][i]:g}, vehicle "
            f"{tj['vehicleId'][i]:g}, frame {tj['frameNumber'][i]:g}")

    keep_t, rep_t = tp.resolve(skip_bad_tracks)
    keep_j, rep_j = jp.resolve(skip_bad_tracks)
    # A track dropped in either drops both its rows and its samples.
    bad = np.union1d(np.unique(tkeys[~keep_t]), np.unique(jkeys[~keep_j]))
    keep_t &= ~np.isin(tkeys, bad)
    keep_j &= ~np.isin(jkeys, bad)
    track_rows = {k: v[keep_t] for k, v in tr.items()}
    if check_units:
        _check_units(path, track_rows)
    traj_rows = {k: v[keep_j] for k, v in tj.items()}
    traj_rows["grid"] = grid[keep_j]
    return track_rows, traj_rows, V.merge_reports([rep_t, rep_j])


def median_speed_ftps(track_rows: dict) -> tuple[float, int]:
    """Median speed (ft/s, frames at 10 Hz) of the moving samples of `tracks` rows.

    Rows as `_read_one` gives them (cells one after another, frames increasing within
    each). Returns (nan, 0) without moving pairs.
    """
    keys = V.track_key(track_rows["ds"], track_rows["veh"])
    i, j = V.consecutive_pairs(keys, track_rows["frame"])
    if len(i) == 0:
        return math.nan, 0
    dt = (track_rows["frame"][j] - track_rows["frame"][i]) / RATE
    v = np.hypot(track_rows["localX"][j] - track_rows["localX"][i],
                 track_rows["localY"][j] - track_rows["localY"][i]) / dt
    v = v[v >= MOVING_FTPS]
    return (float(np.median(v)), len(v)) if len(v) else (math.nan, 0)


def _check_units(path: Path, track_rows: dict) -> None:
    median, npairs = median_speed_ftps(track_rows)
    lo, hi = SPEED_RANGE_FTPS
    if npairs < MIN_PAIRS_FOR_UNITS or lo <= median <= hi:
        return
    hint = ("positions look like metres, not feet (as feet they would give "
            f"{median / FT:.3g} ft/s), or the frames are at a higher rate than 10 Hz"
            if median < lo else "frames are at a lower rate than 10 Hz, or the positions "
            "are in a unit smaller than feet")
    raise TrackError(
        f"implausible speeds: the median speed from position differences of the moving "
        f"samples is {median:.3g} ft/s ({median * FT:.3g} m/s) over {npairs} frame pairs "
        f"at CS-LSTM's 10 Hz, outside {lo:g}-{hi:g} ft/s for NGSIM-like feet; {hint}. "
        f"Pass check_units=False to read the file anyway", path=path, column="tracks")


def _search_pairs(sorted_pairs: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index of each (key, frame) query in lexicographically sorted pairs, -1 if absent."""
    if len(sorted_pairs) == 0:
        return np.full(len(query), -1, np.int64)
    keys = sorted_pairs[:, 0].astype(np.int64)
    lo = np.searchsorted(keys, query[:, 0].astype(np.int64), side="left")
    hi = np.searchsorted(keys, query[:, 0].astype(np.int64), side="right")
    # Frames are increasing within each key: search inside [lo, hi) via an offset key.
    fr = sorted_pairs[:, 1]
    span = np.nanmax(np.abs(fr)) * 2 + 10 if len(fr) else 10
    rank = np.cumsum(np.r_[True, keys[1:] != keys[:-1]]) - 1
    comp = rank * span + fr
    qrank = np.where(hi > lo, rank[np.minimum(lo, len(keys) - 1)], -1)
    qcomp = qrank * span + np.nan_to_num(query[:, 1], nan=-1e18)
    p = np.searchsorted(comp, qcomp)
    p = np.minimum(p, len(comp) - 1)
    ok = (hi > lo) & (comp[p] == qcomp)
    return np.where(ok, p, -1)


def read_cslstm_mat(path: str | Path, *, skip_bad_tracks: bool = False,
                    use_id_map: bool = True, keep_grid: bool = False,
                    check_units: bool = True) -> TrackTable:
    """Read CS-LSTM .mat file(s) (a file or a directory of them) into a TrackTable."""
    path = Path(path)
    files = _mat_files(path)
    parts, samples, reports = [], {}, []
    for f in files:
        tr, tj, rep = _read_one(f, skip_bad_tracks, check_units)
        parts.append((f, tr))
        samples[_split_name(f)] = tj
        reports.append(rep)
    # A vehicle may appear in only one file.
    all_keys = [np.unique(V.track_key(tr["ds"], tr["veh"])) for _, tr in parts]
    seen: dict[int, Path] = {}
    for (f, _tr), ks in zip(parts, all_keys, strict=True):
        dup = [k for k in ks.tolist() if k in seen]
        if dup:
            k = dup[0]
            d, v = V.track_key_parts(k)
            raise TrackError(f"vehicle {v} of dataset {d} is in "
                             f"{seen[k].name} too (a vehicle belongs to one split)", path=f,
                             column="tracks")
        seen.update({k: f for k in ks.tolist()})
    ds = np.concatenate([tr["ds"] for _, tr in parts]).astype(np.int64)
    veh = np.concatenate([tr["veh"] for _, tr in parts]).astype(np.int64)
    frame = np.concatenate([tr["frame"] for _, tr in parts]).astype(np.int64)
    lx = np.concatenate([tr["localX"] for _, tr in parts])
    ly = np.concatenate([tr["localY"] for _, tr in parts])
    # The published split: the file each track came from (-1 for other file names).
    split_of_track_rows = np.concatenate(
        [np.full(len(tr["ds"]), _split_index(f), np.int8) for f, tr in parts])

    # Lanes and lateral labels of the traj rows onto the track rows.
    lane = np.full(len(ds), -1, np.int64)
    sign = np.zeros(len(ds), np.int8)
    lat_label = np.full(len(ds), -1, np.int8)
    keys = V.track_key(ds, veh)
    order = np.lexsort((frame, keys))
    ds, veh, frame, lx, ly, keys, split_of_track_rows = (
        a[order] for a in (ds, veh, frame, lx, ly, keys, split_of_track_rows))
    pairs = np.c_[keys, frame].astype(np.float64)
    for tj in samples.values():
        q = np.c_[V.track_key(tj["datasetId"], tj["vehicleId"]), tj["frameNumber"]]
        p = _search_pairs(pairs, q.astype(np.float64))
        ok = p >= 0
        lane[p[ok]] = tj["laneId"][ok].astype(np.int64)
        sign[p[ok]] = 1
        # CS-LSTM 1 keep, 2 left, 3 right -> index into tasks.LATERAL (keep, left, right)
        lat_label[p[ok]] = tj["lateralManeuver"][ok].astype(np.int64) - 1

    rec, agent = ds.copy(), veh.copy()
    direction = np.zeros(len(ds), np.int8)
    id_map = _load_id_map(path if path.is_dir() else path.parent) if use_id_map else None
    if id_map is not None:
        rec, agent, lane, sign, direction = _apply_id_map(id_map, ds, veh, lane, sign, path)
    t = frame / RATE
    x, y = ly * FT, -lx * FT
    order2 = np.lexsort((frame, agent, rec))
    cols = {"recording": rec, "agent": agent, "frame": frame, "t": t, "x": x, "y": y,
            "lane": lane, "lane_sign": sign, "direction": direction,
            "split": split_of_track_rows, "lat_label": lat_label}
    cols = {k: v[order2] for k, v in cols.items()}
    cols.update(derive_kinematics(cols["recording"], cols["agent"], cols["t"], cols["x"],
                                  cols["y"]))
    n = len(rec)
    cols.update(agent_type=np.zeros(n, np.int8), length=np.zeros(n, np.float32),
                width=np.zeros(n, np.float32))

    # Samples (published split), in original ids when mapped.
    out_samples = {}
    for name, tj in samples.items():
        s_ds = tj["datasetId"].astype(np.int64)
        s_veh = tj["vehicleId"].astype(np.int64)
        s_rec, s_agent = s_ds, s_veh
        if id_map is not None:
            s_rec, s_agent, *_ = _apply_id_map(id_map, s_ds, s_veh,
                                               np.zeros(len(s_ds), np.int64),
                                               np.zeros(len(s_ds), np.int8), path)
        d = {"recording": s_rec.astype(np.int32), "agent": s_agent.astype(np.int64),
             "frame": tj["frameNumber"].astype(np.int64),
             "lat": tj["lateralManeuver"].astype(np.int8),
             "lon": tj["longitudinalManeuver"].astype(np.int8)}
        if keep_grid:
            d["grid"] = tj["grid"].astype(np.int32)
        out_samples[name] = d
    meta = {"source": "cslstm_mat", "frame_rate": RATE,
            "files": {i: str(f) for i, f in enumerate(files)},
            "units_converted": "feet -> metres (0.3048)",
            "position_reference": "as stored (NGSIM-derived files: front bumper)",
            "cslstm_samples": out_samples,
            "cslstm_id_map": id_map is not None, **V.merge_reports(reports)}
    return TrackTable(cols, meta)


def _split_index(path: Path) -> int:
    """Index into tasks.SPLITS of a TrainSet/ValSet/TestSet file, -1 for other names."""
    names = [f.lower() for f in SPLIT_FILES.values()]
    return names.index(path.name.lower()) if path.name.lower() in names else -1


def _load_id_map(directory: Path) -> dict | None:
    p = directory / ID_MAP
    if not p.exists():
        return None
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise TrackError(f"unreadable id map: {e}", path=p) from e


def _apply_id_map(m: dict, ds, veh, lane, sign, path):
    v = m["vehicles"]
    vk = V.track_key(v["dataset_id"], v["vehicle_id"])
    order = np.argsort(vk)
    found, pos = V.lookup(vk[order], V.track_key(ds, veh))
    if not found.all():
        i = int(np.flatnonzero(~found)[0])
        raise TrackError(f"dataset {ds[i]} vehicle {veh[i]} is not in {ID_MAP}", path=path)
    rec = np.asarray(v["recording"], np.int64)[order][pos]
    agent = np.asarray(v["agent"], np.int64)[order][pos]
    # Maps written before direction was kept have none: one direction group.
    dirs = np.asarray(v.get("direction", np.zeros(len(vk))), np.int64)
    direction = dirs[order][pos].astype(np.int8)
    lm = m["lanes"]
    lk = V.track_key(lm["dataset_id"], lm["lane"])  # (dataset, lane) pair keys
    lorder = np.argsort(lk)
    known = sign != 0
    lf, lp = V.lookup(lk[lorder], V.track_key(ds, lane))
    lf &= known
    new_lane = np.where(lf, np.asarray(lm["orig_lane"], np.int64)[lorder][lp], -1)
    new_sign = np.where(lf, np.asarray(lm["lane_sign"], np.int64)[lorder][lp], 0)
    return rec, agent, new_lane, new_sign.astype(np.int8), direction


# ========================================================================= export


def _matlab_round(v: np.ndarray) -> np.ndarray:
    """MATLAB round: halves away from zero."""
    return np.sign(v) * np.floor(np.abs(v) + 0.5)


def _to_10hz(table: TrackTable) -> dict[str, np.ndarray]:
    """The table's columns on CS-LSTM's 10 Hz grid, `frame` = the 10 Hz step.

    `cotdrive_jax.data.resample.resample(table, 10.0)` does the work (see its rules);
    slower tables are refused here first with a message for this exporter.
    """
    rate = table.frame_rate
    if rate < RATE * (1 - 1e-9):
        raise ValueError(f"CS-LSTM .mat files are 10 Hz; this table is at {rate:g} Hz and "
                         f"upsampling would invent motion. Export a source recorded at "
                         f">= 10 Hz (e.g. highD at 25 Hz, NGSIM at 10 Hz).")
    if len(table) == 0:
        raise ValueError("nothing to export: the table has no rows")
    rows = resample(table, RATE)
    cols = dict(rows.cols)
    cols["frame"] = cols.pop("step")
    return cols


def _dataset_ids(rec: np.ndarray) -> np.ndarray:
    u = np.unique(rec)
    if len(u) and u.min() >= 1 and u.max() <= MAX_DATASET_ID:
        return rec.astype(np.int64)
    return (np.searchsorted(u, rec) + 1).astype(np.int64)


def _vehicle_ids(ds: np.ndarray, agent: np.ndarray) -> np.ndarray:
    if len(agent) and agent.min() >= 1 and agent.max() <= MAX_VEHICLE_ID:
        return agent.astype(np.int64)
    out = np.zeros(len(agent), np.int64)
    for d in np.unique(ds):  # one step per recording
        m = ds == d
        u = np.unique(agent[m])
        out[m] = np.searchsorted(u, agent[m]) + 1
    return out


def _export_lanes(ds: np.ndarray, lane: np.ndarray, sign: np.ndarray) -> np.ndarray:
    out = np.zeros(len(lane), np.int64)
    lane = lane.astype(np.int64)
    for d in np.unique(ds):  # one step per recording
        pos = (ds == d) & (sign > 0)
        neg = (ds == d) & (sign < 0)
        out[pos] = lane[pos]
        if neg.any():
            e = lane[neg].min() + lane[neg].max() - lane[neg]
            if pos.any():
                plo, phi = lane[pos].min(), lane[pos].max()
                if e.min() <= phi + 1 and e.max() >= plo - 1:
                    e = e - e.min() + phi + 2
            out[neg] = e
        known = (ds == d) & (sign != 0)
        if known.any() and out[known].min() < 1:
            out[known] += 1 - out[known].min()
    return out


def infer_lanes_from_bands(recording: np.ndarray, direction: np.ndarray, keys: np.ndarray,
                           lane: np.ndarray, lane_sign: np.ndarray,
                           y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lane ids for rows of unknown lane (lane_sign 0) from their lateral position.

    Bands: per (recording, direction, lane_sign, lane), the median world y (lateral) of
    the rows whose lane is known. An unknown row gets the lane of the nearest band
    centre of its group (same recording and direction, and the lane_sign of its track's
    known rows; a track with no known row takes its group's sign where the group has
    one only). Rows farther than 0.75 lane spacing (median distance of adjacent band
    centres; 3.7 m with a single band) from every centre, and rows with no band in
    their group, stay unknown. Returns (lane, lane_sign), new arrays; rows sorted by
    track (keys) then frame.
    """
    lane = np.asarray(lane, np.int64).copy()
    sign = np.asarray(lane_sign, np.int64).copy()
    known = sign != 0
    if known.all() or not known.any():
        return lane, sign
    rec = np.asarray(recording, np.int64)
    dirn = np.asarray(direction, np.int64)
    y = np.asarray(y, np.float64)
    # Each track's sign from its known rows (0 where none or mixed).
    first, _ = track_bounds(keys)
    tid = np.cumsum(np.r_[True, keys[1:] != keys[:-1]]) - 1 if len(keys) else keys
    ntr = int(tid.max()) + 1
    smax = np.full(ntr, -2, np.int64)
    smin = np.full(ntr, 2, np.int64)
    np.maximum.at(smax, tid[known], sign[known])
    np.minimum.at(smin, tid[known], sign[known])
    track_sign = np.where((smax == smin) & (smax != -2), smax, 0)[tid]
    group = V.track_key(rec, dirn)  # (recording, direction) pairs
    by_group = np.argsort(group, kind="stable")
    g_sorted = group[by_group]
    g_start = np.flatnonzero(np.r_[True, g_sorted[1:] != g_sorted[:-1]])
    for a, b in zip(g_start, np.r_[g_start[1:], len(g_sorted)], strict=True):
        rows = by_group[a:b]  # one step per (recording, direction) group
        kn = known[rows]
        if kn.all() or not kn.any():
            continue
        g_signs = np.unique(sign[rows[kn]])
        want = np.where(track_sign[rows] != 0, track_sign[rows],
                        g_signs[0] if len(g_signs) == 1 else 0)
        for sg in g_signs:
            band = rows[kn & (sign[rows] == sg)]
            lanes_g, inv = np.unique(lane[band], return_inverse=True)
            centres = np.array([np.median(y[band[inv == k]]) for k in range(len(lanes_g))])
            by_y = np.argsort(centres)
            centres, lanes_g = centres[by_y], lanes_g[by_y]
            spacing = float(np.median(np.diff(centres))) if len(centres) > 1 else 3.7
            todo = rows[~kn & (want == sg)]
            if len(todo) == 0:
                continue
            d = np.abs(y[todo, None] - centres[None, :])
            best = np.argmin(d, axis=1)
            close = d[np.arange(len(todo)), best] <= 0.75 * spacing
            lane[todo[close]] = lanes_g[best[close]]
            sign[todo[close]] = sg
    return lane, sign


def cslstm_labels(keys: np.ndarray, lane: np.ndarray, known: np.ndarray,
                  local_y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lateral (1 keep, 2 left, 3 right) and longitudinal (1, 2 braking) labels per row.

    Rows sorted by (track, frame); `lane` larger = right; indices into each track as in
    preprocess_data.m (track positions, not frame numbers).
    """
    first, last = track_bounds(keys)
    i = np.arange(len(keys))
    ub = np.minimum(last, i + LAT_WINDOW)
    lb = np.maximum(first, i - LAT_WINDOW)
    kn_ub = known[ub] & known
    kn_lb = known[lb] & known
    right = (kn_ub & (lane[ub] > lane)) | (kn_lb & (lane > lane[lb]))
    left = (kn_ub & (lane[ub] < lane)) | (kn_lb & (lane < lane[lb]))
    lat = np.where(right, 3, np.where(left, 2, 1)).astype(np.int8)
    ub = np.minimum(last, i + LON_FUT)
    lb = np.maximum(first, i - LON_HIST)
    edge = (ub == i) | (lb == i)
    with np.errstate(divide="ignore", invalid="ignore"):
        v_hist = (local_y[i] - local_y[lb]) / (i - lb)
        v_fut = (local_y[ub] - local_y[i]) / (ub - i)
        ratio = v_fut / v_hist
    lon = np.where(~edge & (ratio < BRAKE_RATIO), 2, 1).astype(np.int8)
    return lat, lon


def cslstm_grid(ds: np.ndarray, frame: np.ndarray, lane: np.ndarray, known: np.ndarray,
                local_y: np.ndarray, vid: np.ndarray, *, chunk: int = 200_000) -> np.ndarray:
    """(N, 39) neighbour ids: 13 cells of 15 ft x (left, same, right) lane, 0 = empty."""
    n = len(ds)
    grid = np.zeros((n, 39), np.int64)
    cand = np.flatnonzero(known)
    if len(cand) == 0:
        return grid
    fmin = int(frame.min())
    lmin = int(lane[cand].min())
    nl = int(lane[cand].max()) - lmin + 3
    nf = int(frame.max()) - fmin + 1

    def gkey(d, f, ln):
        return (d.astype(np.int64) * nf + (f.astype(np.int64) - fmin)) * nl + (
            ln.astype(np.int64) - lmin + 1)

    ck = gkey(ds[cand], frame[cand], lane[cand])
    order = np.lexsort((local_y[cand], ck))
    cand, ck = cand[order], ck[order]
    ukeys, rank = np.unique(ck, return_inverse=True)
    ymin = float(local_y[cand].min())
    width = float(local_y[cand].max()) - ymin + 4 * GRID_RANGE
    comp = rank * width + (local_y[cand] - ymin)
    egos = np.flatnonzero(known)
    for s in range(0, len(egos), chunk):
        e = egos[s:s + chunk]
        for off, base in ((-1, 1), (0, 14), (1, 27)):
            ln = lane[e] + off
            ok_lane = (ln >= lmin - 1) & (ln <= lmin + nl - 2)
            gk = gkey(ds[e], frame[e], np.clip(ln, lmin - 1, lmin + nl - 2))
            p = np.minimum(np.searchsorted(ukeys, gk), len(ukeys) - 1)
            has = ok_lane & (ukeys[p] == gk)
            if not has.any():
                continue
            e2, r = e[has], p[has]
            yrel = local_y[e2] - ymin
            lo = np.searchsorted(comp, r * width + yrel - GRID_RANGE - 1.0, side="left")
            hi = np.searchsorted(comp, r * width + yrel + GRID_RANGE + 1.0, side="right")
            cnt = hi - lo
            ego = np.repeat(e2, cnt)
            jj = cand[np.repeat(lo, cnt) + np.arange(cnt.sum())
                      - np.repeat(np.r_[0, np.cumsum(cnt)[:-1]], cnt)]
            dy = local_y[jj] - local_y[ego]
            keep = (np.abs(dy) < GRID_RANGE) & (ds[jj] == ds[ego]) & (frame[jj] == frame[ego])
            keep &= lane[jj] == lane[ego] + off
            if off == 0:
                keep &= dy != 0
            ego, jj, dy = ego[keep], jj[keep], dy[keep]
            cell = base + _matlab_round((dy + GRID_RANGE) / CELL).astype(np.int64)  # 1-based
            np.maximum.at(grid, (ego, cell - 1), vid[jj])
    return grid


SPLIT_RULES = ("auto", "table", "random", "id_threshold")


def export_cslstm_mat(table: TrackTable, out_dir: str | Path, *, seed: int,
                      fractions: tuple[float, float, float] = DEFAULT_FRACTIONS,
                      split: str = "auto", infer_lanes: bool = True,
                      published_labels: bool = True) -> dict[str, Any]:
    """Write TrainSet/ValSet/TestSet.mat + cslstm_ids.json into out_dir (see module doc).

    `infer_lanes`: give rows of unknown lane the lane of their lateral band (step 4);
    `published_labels`: lateral labels from the table's `lat_label` where >= 0 (step 5).
    """
    import scipy.io as sio

    if split not in SPLIT_RULES:
        raise ValueError(f"split must be one of {SPLIT_RULES}, got {split!r}")
    published = len(table) > 0 and bool((table["split"] >= 0).all())
    if split == "table" and not published:
        raise ValueError("split='table' needs a published split on every row (the table's "
                         "'split' column); this table has none or only some")
    if split == "auto":
        split = "table" if published else "random"
    out_dir = Path(out_dir)
    ours = set(SPLIT_FILES.values()) | {ID_MAP, OUTPUT_MARKER}
    if out_dir.exists():
        other = [p.name for p in out_dir.iterdir() if p.name not in ours]
        if other:
            raise FileExistsError(f"{out_dir} holds other files {sorted(other)[:5]}; the "
                                  f"exporter replaces the directory as a whole")
    r = _to_10hz(table)
    if len(r["agent"]) == 0:
        raise ValueError("nothing to export: the table has no rows (at 10 Hz)")
    ds = _dataset_ids(np.asarray(r["recording"], np.int64))
    vid = _vehicle_ids(ds, np.asarray(r["agent"], np.int64))
    frame = np.asarray(r["frame"], np.int64)
    order = np.lexsort((frame, vid, ds))
    r = {k: v[order] for k, v in r.items()}
    ds, vid, frame = ds[order], vid[order], frame[order]
    keys = V.track_key(ds, vid)
    lane_in = np.asarray(r["lane"], np.int64)
    sign = np.asarray(r["lane_sign"], np.int64)
    if infer_lanes:
        lane_in, sign = infer_lanes_from_bands(r["recording"], r["direction"], keys,
                                               lane_in, sign, r["y"])
    lane_e = _export_lanes(ds, lane_in, sign)
    known = sign != 0
    local_x = -np.asarray(r["y"], np.float64) / FT
    local_y = np.asarray(r["x"], np.float64) / FT

    lat, lon = cslstm_labels(keys, lane_e, known, local_y)
    if published_labels:
        pub = np.asarray(r["lat_label"], np.int64)
        lat = np.where(pub >= 0, pub + 1, lat).astype(np.int8)
    grid = cslstm_grid(ds, frame, lane_e, known, local_y, vid)

    if split == "table":
        split_idx = np.asarray(r["split"], np.int8)
    elif split == "random":
        split_idx = assign_splits(r["recording"], r["agent"], seed=seed, fractions=fractions)
    else:
        split_idx = np.full(len(ds), 2, np.int8)
        for d in np.unique(ds):
            m = ds == d
            mx = vid[m].max()
            ul1 = _matlab_round(np.array(fractions[0] * mx))
            ul2 = _matlab_round(np.array((fractions[0] + fractions[1]) * mx))
            split_idx[m] = np.where(vid[m] <= ul1, 0, np.where(vid[m] <= ul2, 1, 2))

    first, last = track_bounds(keys)
    ntrack = last - first + 1
    hist_ok = (ntrack > MIN_HISTORY) & (frame[np.minimum(first + MIN_HISTORY, last)] <= frame)
    fut_ok = frame[last] > frame + 1
    sample = hist_ok & fut_ok

    traj_all = np.zeros((len(ds), 47), np.float64)
    traj_all[:, 0], traj_all[:, 1], traj_all[:, 2] = ds, vid, frame
    traj_all[:, 3], traj_all[:, 4], traj_all[:, 5] = local_x, local_y, lane_e
    traj_all[:, 6], traj_all[:, 7] = lat, lon
    traj_all[:, 8:] = grid

    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    bounds = np.r_[starts, len(keys)]
    counts = {}
    with atomic_dir(out_dir) as tmp:
        for si, name in enumerate(SPLIT_FILES):
            in_split = split_idx == si
            traj = traj_all[in_split & sample]
            st = starts[in_split[starts]]
            if len(st):
                cells = np.empty((int(ds[st].max()), int(vid[st].max())), object)
            else:
                cells = np.empty((0, 0), object)
            empty = np.zeros((0, 0))  # MATLAB's [] for absent vehicles
            for idx in range(cells.size):
                cells.flat[idx] = empty
            ti = np.searchsorted(starts, st)
            for a, b in zip(bounds[ti], bounds[ti + 1], strict=True):  # one step per track
                cells[ds[a] - 1, vid[a] - 1] = np.vstack(
                    [frame[a:b].astype(np.float64), local_x[a:b], local_y[a:b]])
            sio.savemat(str(tmp / SPLIT_FILES[name]), {"traj": traj, "tracks": cells},
                        do_compression=True)
            counts[name] = {"samples": int(len(traj)), "vehicles": int(len(st))}
        first_rows = starts
        lane_map = np.unique(np.c_[ds[known], lane_e[known], lane_in[known], sign[known]],
                             axis=0) if known.any() else np.zeros((0, 4))
        mapping = {
            "format": "cslstm_mat", "units": "feet", "frame_rate": RATE,
            "axes": "localX = -y / 0.3048 (lateral, + right), localY = x / 0.3048 "
                    "(longitudinal, along travel)",
            "source": table.meta.get("source"), "source_frame_rate": table.frame_rate,
            "seed": seed, "fractions": list(fractions), "split_rule": split,
            "counts": counts,
            "vehicles": {"dataset_id": ds[first_rows], "vehicle_id": vid[first_rows],
                         "recording": np.asarray(r["recording"])[first_rows],
                         "agent": np.asarray(r["agent"])[first_rows],
                         "direction": np.asarray(r["direction"])[first_rows],
                         "split": [list(SPLIT_FILES)[i] for i in split_idx[first_rows]]},
            "lanes": {"dataset_id": lane_map[:, 0], "lane": lane_map[:, 1],
                      "orig_lane": lane_map[:, 2], "lane_sign": lane_map[:, 3]},
        }
        from cotdrive_jax.io_utils import _jsonable

        (tmp / ID_MAP).write_text(json.dumps(mapping, indent=1, sort_keys=True,
                                             default=_jsonable) + "\n")
    return {"out_dir": str(out_dir), "counts": counts,
            "files": [str(out_dir / f) for f in (*SPLIT_FILES.values(), ID_MAP)]}


# ============================================================================ CLI


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cotdrive_jax.data.readers.cslstm_mat",
                                 description="CS-LSTM .mat export of any supported source")
    sub = ap.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("export", help="read a source and write TrainSet/ValSet/TestSet.mat")
    ex.add_argument("--source", required=True, help="reader kind (highd, ngsim, ...)")
    ex.add_argument("--path", required=True, help="source file or directory")
    ex.add_argument("--out", required=True, help="output directory")
    ex.add_argument("--seed", type=int, required=True)
    ex.add_argument("--fractions", type=float, nargs=3, default=list(DEFAULT_FRACTIONS))
    ex.add_argument("--split", choices=SPLIT_RULES, default="auto")
    ex.add_argument("--skip-bad-tracks", action="store_true")
    ex.add_argument("--option", type=config_loader.option, action="append", default=[],
                    help="reader option key=value (repeatable)")
    args = ap.parse_args(argv)
    from cotdrive_jax.data.readers import read_source

    try:
        table = read_source(args.source, args.path, skip_bad_tracks=args.skip_bad_tracks,
                            **dict(args.option))
        summary = export_cslstm_mat(table, args.out, seed=args.seed,
                                    fractions=tuple(args.fractions), split=args.split)
    except (TrackError, ValueError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    summary["skipped_tracks"] = table.meta.get("skipped_tracks", 0)
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
