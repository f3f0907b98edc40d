"""Any TrackTable -> CS-LSTM `.mat` files (`export_cslstm_mat`; format: cslstm_format.py).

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
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from cotdrive_jax.data import validate as V
from cotdrive_jax.data.readers.cslstm_format import (
    FT,
    ID_MAP,
    MAX_DATASET_ID,
    MAX_VEHICLE_ID,
    MIN_HISTORY,
    RATE,
    SPLIT_FILES,
)
from cotdrive_jax.data.readers.cslstm_labels import (
    _matlab_round,
    cslstm_grid,
    cslstm_labels,
    infer_lanes_from_bands,
)
from cotdrive_jax.data.resample import resample
from cotdrive_jax.data.splits import DEFAULT_FRACTIONS, assign_splits
from cotdrive_jax.data.tracks import TrackTable, track_bounds
from cotdrive_jax.io_utils import OUTPUT_MARKER, _jsonable, atomic_dir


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


SPLIT_RULES = ("auto", "table", "random", "id_threshold")


def export_cslstm_mat(table: TrackTable, out_dir: str | Path, *, seed: int,
                      fractions: tuple[float, float, float] = DEFAULT_FRACTIONS,
                      split: str = "auto", infer_lanes: bool = True,
                      published_labels: bool = True) -> dict[str, Any]:
    """Write TrainSet/ValSet/TestSet.mat + cslstm_ids.json into out_dir (see module doc).

    `infer_lanes`: give rows of unknown lane the lane of their lateral band (step 4);
    `published_labels`: lateral labels from the table's `lat_label` where >= 0 (step 5).
    """
    import scipy.io as sio  # why: scipy takes seconds to import; only .mat I/O needs it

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
        (tmp / ID_MAP).write_text(json.dumps(mapping, indent=1, sort_keys=True,
                                             default=_jsonable) + "\n")
    return {"out_dir": str(out_dir), "counts": counts,
            "files": [str(out_dir / f) for f in (*SPLIT_FILES.values(), ID_MAP)]}
