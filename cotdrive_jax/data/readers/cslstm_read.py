"""CS-LSTM `.mat` files -> TrackTable (`read_cslstm_mat`; format: cslstm_format.py).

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
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from cotdrive_jax.data import validate as V
from cotdrive_jax.data.readers.cslstm_format import (
    FT,
    ID_MAP,
    MIN_PAIRS_FOR_UNITS,
    MOVING_FTPS,
    RATE,
    SPEED_RANGE_FTPS,
    SPLIT_FILES,
    TRAJ_COLUMNS,
)
from cotdrive_jax.data.tracks import TrackError, TrackTable, derive_kinematics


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
    import scipy.io as sio  # why: scipy takes seconds to import; only .mat I/O needs it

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
