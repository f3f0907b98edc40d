"""What preprocess_data.m computes per 10 Hz row, for the CS-LSTM export (cslstm_export.py).

`cslstm_labels`: the lateral (1 keep, 2 left, 3 right: the lane 40 frames ahead /
behind) and longitudinal (1 normal, 2 braking: vFut / vHist < 0.8) labels, indices into
each track as the .m file takes them; `cslstm_grid`: the (N, 39) neighbour ids, 13 cells
of 15 ft x (left, same, right) lane, the larger id winning a shared cell;
`infer_lanes_from_bands`: lanes for rows of unknown lane from the lane bands of their
recording (export step 4).
"""

from __future__ import annotations

import numpy as np

from cotdrive_jax.data import validate as V
from cotdrive_jax.data.readers.cslstm_format import (
    BRAKE_RATIO,
    CELL,
    GRID_RANGE,
    LAT_WINDOW,
    LON_FUT,
    LON_HIST,
)
from cotdrive_jax.data.tracks import track_bounds


def _matlab_round(v: np.ndarray) -> np.ndarray:
    """MATLAB round: halves away from zero."""
    return np.sign(v) * np.floor(np.abs(v) + 0.5)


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
