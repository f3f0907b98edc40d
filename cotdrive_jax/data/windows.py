"""Track table -> prediction windows, vectorised with numpy (no Python loop per window).

`make_windows(table, task, seed=...)` returns one dict of arrays per `tasks.window_schema`
with a leading windows axis. Steps:

1. resample the tracks onto the task's grid (resample.py);
2. centres: every row (every `stride`-th grid step) whose track holds `required_hist`
   contiguous history points up to t0 and `min_fut_steps` contiguous future points;
3. neighbours: the agents present at t0 in the same (recording, direction), within
   `neighbour_radius_m`, nearest first, up to `max_neighbours`; missing ones masked;
4. history of target and neighbours, future of the target, gathered by row arithmetic
   (rows of a track are consecutive, so step s - k sits k rows earlier unless the track
   has a gap; tracks with gaps fall back to a binary search);
5. target frame: origin at the target's t0 position, +y forward, +x right; highway
   forward is +x of the normalised world, urban forward is the target's heading;
6. labels (labels.py) and the split of the target's (recording, agent) (splits.py).
"""

from __future__ import annotations

import numpy as np

from cotdrive_jax.data import labels as labels_lib
from cotdrive_jax.data.resample import Rows, resample
from cotdrive_jax.data.splits import DEFAULT_FRACTIONS, SplitPlan, plan_splits
from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL, SPLITS, TaskSpec, window_schema
from cotdrive_jax.data.tracks import TrackTable, track_bounds, wrap_angle

# Upper bound on (windows x candidates) held at once in the neighbour search.
_NEIGHBOUR_BUDGET = 1 << 22


def make_windows(table: TrackTable, task: TaskSpec, *, seed: int,
                 fractions=DEFAULT_FRACTIONS, split_by: str = "auto",
                 plan: SplitPlan | None = None, chunk: int = 8192) -> dict[str, np.ndarray]:
    """Windows of `table`; `plan` (from `splits.plan_splits` over the whole dataset, as
    prepare makes it) or, without one, a plan of this table by `split_by`. Windows the
    plan drops (a time-block split's gaps) are not returned."""
    rows = resample(table, task.rate_hz)
    if task.highway:
        check_travel_direction(rows)
        check_lanes(rows, task)
    if plan is None:
        plan = plan_splits(table, seed=seed, fractions=fractions, split_by=split_by,
                           span_s=window_span_s(task))
    index = _RowIndex(rows)
    centres = find_centres(rows, index, task)
    centre_split = plan.centre_splits(rows, centres, span_before_s=(task.hist_steps - 1)
                                      * task.dt, span_after_s=task.fut_steps * task.dt)
    keep = centre_split >= 0
    centres, centre_split = centres[keep], centre_split[keep]
    packed = _pack(rows, index)
    blocks = _Blocks(packed, task.hist_steps, task.fut_steps)
    packed_has_nan = bool(np.isnan(packed[:, 5]).any())
    schema = window_schema(task)
    out = {k: np.zeros((len(centres),) + shape, dtype) for k, (shape, dtype) in schema.items()}
    for s in range(0, len(centres), chunk):
        part = slice(s, s + chunk)
        _windows_for(rows, packed, blocks, index, task, centres[part], centre_split[part],
                     {k: v[part] for k, v in out.items()}, packed_has_nan)
    return out


def window_span_s(task: TaskSpec) -> float:
    """Seconds from a window's first history point to its last future point."""
    return (task.hist_steps - 1 + task.fut_steps) * task.dt


def carriageway(rows: Rows) -> np.ndarray:
    """Per row, recording * 256 + direction: one key per carriageway of a recording."""
    return rows["recording"].astype(np.int64) * 256 + rows["direction"].astype(np.int64)


def check_travel_direction(rows: Rows, *, min_speed: float = 2.0) -> None:
    """Highway windows take forward = +x: refuse tracks that do not travel +x.

    The highway readers (highD, NGSIM, CS-LSTM .mat, SUMO) normalise every carriageway
    to +x; a map-frame source (CommonRoad, ApolloScape) does not, and its windows would
    have forward and left/right wrong.
    """
    moving = rows["speed"] > min_speed
    if not moving.any():
        return
    uniq, inv = np.unique(carriageway(rows)[moving], return_inverse=True)
    forward = np.bincount(inv, np.cos(rows["heading"][moving]) > 0.5) / np.bincount(inv)
    bad = forward < 0.9
    if bad.any():
        g = uniq[np.argmax(bad)]
        raise ValueError(
            f"{rows.meta.get('source', 'tracks')}: recording {g // 256} (direction "
            f"{g % 256}) does not travel along +x ({forward[bad][0]:.0%} of moving rows "
            f"head within 60 deg of +x); the highway task needs tracks normalised to one "
            f"direction of travel, as the highD/NGSIM/SUMO readers give. Use the urban "
            f"task, which rotates each window by its target's heading")


def check_lanes(rows: Rows, task: TaskSpec) -> None:
    """Highway lateral labels are lane changes: refuse a carriageway without lanes.

    Where `task.lanes_required` is False, such tracks are labelled by their lateral
    displacement instead (more than half a lane, 1.75 m, within +-4 s).
    """
    if not task.lanes_required or len(rows) == 0:
        return
    known = (rows["lane"] >= 0) & (rows["lane_sign"] != 0)
    uniq, inv = np.unique(carriageway(rows), return_inverse=True)
    without = np.bincount(inv, known) == 0
    if without.any():
        g = uniq[np.argmax(without)]
        files = rows.meta.get("files") or {}
        where = files.get(int(g // 256), files.get(str(g // 256))) if isinstance(
            files, dict) else None
        raise ValueError(
            f"{where or rows.meta.get('source', 'tracks')}: recording {g // 256} has no lane "
            f"ids (lane -1 on every row); the highway task's lateral labels are lane "
            f"changes and need lanes (a CommonRoad file needs its lanelet network). Pass "
            f"the task override lanes_required=False to label by lateral displacement")


def _pack(rows: Rows, index: _RowIndex) -> np.ndarray:
    """(rows, 6) float32 in the order of tasks.FEATURES, so one gather yields a history.

    Positions are (right, forward) of the normalised world frame (-y, x) relative to the
    recording's mean position (float32 then keeps millimetres on any map); the lane
    channel is lane * lane_sign (grows to the right), NaN where the lane is unknown.
    """
    ref_x, ref_y = _recording_reference(rows)
    packed = np.empty((len(rows), 6), np.float32)
    packed[:, 0] = -(rows["y"] - ref_y)
    packed[:, 1] = rows["x"] - ref_x
    packed[:, 2] = rows["heading"]
    packed[:, 3] = rows["speed"]
    packed[:, 4] = rows["accel"]
    packed[:, 5] = np.where(index.lane_known,
                            rows["lane"] * rows["lane_sign"].astype(np.float32), np.nan)
    return packed


def _recording_reference(rows: Rows) -> tuple[np.ndarray, np.ndarray]:
    rec = rows["recording"]
    if len(rec) == 0:
        return np.zeros(0), np.zeros(0)
    uniq, inv = np.unique(rec, return_inverse=True)
    cnt = np.bincount(inv)
    mx = np.bincount(inv, rows["x"]) / cnt
    my = np.bincount(inv, rows["y"]) / cnt
    return mx[inv], my[inv]


class _RowIndex:
    """Per-row lookups shared by every gather: track bounds, gap flags, sorted keys."""

    def __init__(self, rows: Rows):
        track = rows["track"]
        step = rows["step"]
        self.n = len(track)
        self.first, self.last = track_bounds(track)
        gap = np.r_[False, (track[1:] == track[:-1]) & (step[1:] != step[:-1] + 1)]
        gaps_per_track = np.bincount(track, weights=gap, minlength=track.max() + 1
                                     if self.n else 0)
        self.track_has_gap = gaps_per_track[track] > 0 if self.n else np.zeros(0, bool)
        self.composite = track * (1 << 32) + step  # sorted: rows are (track, step) ordered
        self.track, self.step = track, step
        # Rows grouped by (recording, direction, step): who is on the road together.
        self.group = ((rows["recording"].astype(np.int64) << 40)
                      + (rows["direction"].astype(np.int64) << 32) + step)
        self.group_order = np.argsort(self.group, kind="stable")
        self.group_sorted = self.group[self.group_order]
        # Lanes: known where the source gives an id and its direction; per row the
        # nearest row at or before / at or after it with a known lane (-1 / n where none;
        # callers keep only results inside their own track span).
        self.lane_known = (rows["lane"] >= 0) & (rows["lane_sign"] != 0)
        idx = np.arange(self.n)
        self.prev_known = np.maximum.accumulate(np.where(self.lane_known, idx, -1)) \
            if self.n else idx
        self.next_known = np.minimum.accumulate(
            np.where(self.lane_known, idx, self.n)[::-1])[::-1] if self.n else idx

    def offset_rows(self, base: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Row index holding step(base) + offset of base's track, and whether it exists.

        base: (...) row indices, -1 = none; offsets: (k,). Returns (..., k) arrays.
        """
        b = base[..., None]
        has = b >= 0
        bc = np.where(has, b, 0)
        j = bc + offsets
        jc = np.clip(j, 0, max(self.n - 1, 0))
        ok = has & (j >= 0) & (j < self.n) & (self.track[jc] == self.track[bc]) & (
            self.step[jc] == self.step[bc] + offsets)
        redo = has & ~ok & self.track_has_gap[bc]
        if redo.any():
            want = (self.composite[bc] + offsets)[redo]
            pos = np.clip(np.searchsorted(self.composite, want), 0, max(self.n - 1, 0))
            found = self.composite[pos] == want
            jc[redo] = np.where(found, pos, jc[redo])
            ok[redo] = found
        return np.where(ok, jc, 0), ok


def find_centres(rows: Rows, index: _RowIndex, task: TaskSpec) -> np.ndarray:
    """Row indices of window centres (t0 rows)."""
    n = len(rows)
    if n == 0:
        return np.zeros(0, np.int64)
    i = np.arange(n)
    back, ahead = task.required_hist - 1, task.min_fut_steps
    # Gap-free tracks: the points needed are exactly the neighbouring rows.
    good = (i - index.first >= back) & (index.last - i >= ahead) & ~index.track_has_gap
    gappy = np.flatnonzero(index.track_has_gap)
    if len(gappy):
        _, ok = index.offset_rows(gappy, np.r_[np.arange(-back, 0), np.arange(1, ahead + 1)])
        good[gappy[ok.all(-1)]] = True
    good &= rows["step"] % task.stride == 0
    return np.flatnonzero(good)


class _Blocks:
    """Row blocks of the packed state: `past[r]` is rows r-H+1..r flattened, `future[r]`
    rows r+1..r+F, as strided views, so a whole history is one row of a 2-D gather
    (about 15x faster than gathering H rows separately)."""

    def __init__(self, packed: np.ndarray, h: int, f: int):
        n, c = packed.shape
        self.h, self.f, self.c = h, f, c
        self._past_pad = np.concatenate([np.zeros((h - 1, c), packed.dtype), packed])
        self._fut_pad = np.concatenate([packed, np.zeros((f + 1, c), packed.dtype)])
        item = packed.itemsize
        self.past = np.lib.stride_tricks.as_strided(
            self._past_pad, shape=(n, h * c), strides=(c * item, item), writeable=False)
        self.future = np.lib.stride_tricks.as_strided(
            self._fut_pad[1:], shape=(n, f * c), strides=(c * item, item), writeable=False)


def _gather(blocks: _Blocks, packed: np.ndarray, index: _RowIndex, rows: np.ndarray,
            past: bool) -> tuple[np.ndarray, np.ndarray]:
    """(..., T, C) states and (..., T) validity of the history (past=True, up to and
    including each row) or future (after it) of `rows` (-1 = no agent)."""
    has = rows >= 0
    r = np.where(has, rows, 0)
    if past:
        t = blocks.h
        out = blocks.past[r].reshape(rows.shape + (t, blocks.c))
        before = r - index.first[r]
        valid = np.arange(t) >= (t - 1) - before[..., None]
        offsets = np.arange(-(t - 1), 1)
    else:
        t = blocks.f
        out = blocks.future[r].reshape(rows.shape + (t, blocks.c))
        after = index.last[r] - r
        valid = np.arange(t) < after[..., None]
        offsets = np.arange(1, t + 1)
    valid &= has[..., None]
    gap = has & index.track_has_gap[r]
    if gap.any():
        g_rows, ok = index.offset_rows(rows[gap], offsets)
        out[gap] = packed[g_rows]
        valid[gap] = ok
    return out, valid


def _neighbours(rows: Rows, index: _RowIndex, centres: np.ndarray,
                task: TaskSpec) -> np.ndarray:
    """(W, max_neighbours) row indices of the nearest agents at t0, -1 where none."""
    w, k = len(centres), task.max_neighbours
    out = np.full((w, k), -1, np.int64)
    if w == 0 or k == 0:
        return out
    order, sorted_group = index.group_order, index.group_sorted
    g = index.group[centres]
    lo = np.searchsorted(sorted_group, g, "left")
    size = np.searchsorted(sorted_group, g, "right") - lo
    x, y = rows["x"], rows["y"]
    r2 = task.neighbour_radius_m ** 2
    gmax = int(size.max())
    step = max(1, _NEIGHBOUR_BUDGET // max(gmax, 1))
    for s in range(0, w, step):
        c = centres[s:s + step]
        cand = np.arange(gmax)
        inside = cand[None, :] < size[s:s + step, None]
        members = order[np.minimum(lo[s:s + step, None] + cand, len(order) - 1)]
        d2 = (x[members] - x[c, None]) ** 2 + (y[members] - y[c, None]) ** 2
        d2 = np.where(inside & (members != c[:, None]) & (d2 <= r2), d2, np.inf)
        if gmax > k:
            part = np.argpartition(d2, k - 1, axis=1)[:, :k]
        else:
            part = np.broadcast_to(np.arange(gmax), (len(c), gmax))
        pd = np.take_along_axis(d2, part, 1)
        srt = np.argsort(pd, axis=1, kind="stable")
        part = np.take_along_axis(part, srt, 1)
        pd = np.take_along_axis(pd, srt, 1)
        chosen = np.take_along_axis(members, part, 1)
        out[s:s + step, :part.shape[1]] = np.where(np.isfinite(pd), chosen, -1)
    return out


def _windows_for(rows: Rows, packed: np.ndarray, blocks: _Blocks, index: _RowIndex,
                 task: TaskSpec, centres: np.ndarray, centre_split: np.ndarray, out: dict,
                 packed_has_nan: bool) -> None:
    """Fill `out` (views of the result arrays for these centres) in place."""
    w = len(centres)
    nb = _neighbours(rows, index, centres, task)
    agents = np.concatenate([centres[:, None], nb], axis=1)  # (W, A)
    agent_valid = agents >= 0

    # History of every agent, (W, A, H, 6), in one gather into the final layout.
    gathered, hist_valid = _gather(blocks, packed, index, agents, past=True)
    centre = packed[centres]  # (W, 6)
    lane_known = ~np.isnan(centre[:, 5])
    shift = centre.copy()
    shift[:, 2:5] = 0.0
    shift[~lane_known, 5] = np.nan  # lane offsets mean nothing without the target's lane
    hist = out["hist"]
    np.subtract(gathered, shift[:, None, None, :], out=hist)
    del gathered
    if task.highway:
        # Forward is +x of the normalised world: no rotation, headings already relative.
        theta = np.zeros(w, np.float32)
    else:
        # Urban: rotate so the target heads +y (world heading theta is forward).
        theta = centre[:, 2].copy()
        _rotate_into_target_frame(hist, theta)
        hist[..., 2] = wrap_angle(hist[..., 2] - theta[:, None, None])  # stays float32
    if packed_has_nan or not lane_known.all():
        lane_valid = hist_valid & ~np.isnan(hist[..., 5])
        np.nan_to_num(hist[..., 5], copy=False, nan=0.0)
    else:
        lane_valid = hist_valid
    hist *= hist_valid[..., None]
    out["hist_valid"][:] = hist_valid
    out["lane_valid"][:] = lane_valid

    # Target future, (W, F, 2).
    gf, fut_valid = _gather(blocks, packed, index, centres, past=False)
    fut = gf[..., :2] - centre[:, None, :2]
    if not task.highway:
        _rotate_into_target_frame(fut[:, None], theta)
    out["fut"][:] = fut * fut_valid[..., None]
    out["fut_valid"][:] = fut_valid

    lat = _lateral(rows, index, task, centres, lane_known, gf[..., 2], fut_valid, theta)
    published = rows["lat_label"][centres]  # e.g. a CS-LSTM .mat traj's own label
    out["lat"][:] = np.where(published >= 0, published, lat)
    out["lon"][:] = labels_lib.longitudinal(
        hist_speed=hist[:, 0, :, 3], hist_valid=hist_valid[:, 0],
        fut_speed=gf[..., 3], fut_valid=fut_valid,
        decel_ratio=task.decel_ratio, accel_ratio=task.accel_ratio,
        min_speed_mps=task.min_speed_mps)

    safe = np.where(agent_valid, agents, 0)
    out["agent_valid"][:] = agent_valid
    out["agent_type"][:] = rows["agent_type"][safe] * agent_valid
    out["agent_size"][..., 0] = rows["length"][safe] * agent_valid
    out["agent_size"][..., 1] = rows["width"][safe] * agent_valid
    out["lane_known"][:] = lane_known
    out["recording"][:] = rows["recording"][centres]
    out["agent_id"][:] = rows["agent"][centres]
    out["frame"][:] = rows["frame"][centres]
    out["t0"][:] = rows["t"][centres]
    out["origin"][:, 0] = rows["x"][centres]  # float64 world position
    out["origin"][:, 1] = rows["y"][centres]
    out["theta"][:] = theta
    out["neighbour_id"][:] = np.where(nb >= 0, rows["agent"][np.where(nb >= 0, nb, 0)], -1)
    out["split"][:] = centre_split


def _rotate_into_target_frame(xy: np.ndarray, theta: np.ndarray) -> None:
    """In place: (W, A, T, >=2) world-aligned (right, forward) = (-dy, dx) -> target frame.

    With forward f = (cos t, sin t) and right r = (sin t, -cos t) in world (x, y):
    local_right = dx sin t - dy cos t, local_forward = dx cos t + dy sin t.
    """
    c = np.cos(theta)[:, None, None]
    s = np.sin(theta)[:, None, None]
    dx, dy = xy[..., 1].copy(), -xy[..., 0]
    xy[..., 0] = dx * s - dy * c
    xy[..., 1] = dx * c + dy * s


def _lateral(rows: Rows, index: _RowIndex, task: TaskSpec, centres, lane_known, fut_heading,
             fut_valid, theta) -> np.ndarray:
    """Lateral labels; fut_heading (W, F) world headings of the target's future.

    Urban: heading change; highway: lanes, or lateral offsets without lanes; either way
    "keep" for a target that stays within `task.min_path_m` of its t0 position over the
    window's valid history and future (labels.keep_if_standing).
    """
    # Farthest valid history / future point from t0, in world metres (float64 rows).
    offsets = np.r_[np.arange(-(task.hist_steps - 1), 0), np.arange(1, task.fut_steps + 1)]
    around, ok = index.offset_rows(centres, offsets)
    path_m = labels_lib.path_extent(rows["x"][around] - rows["x"][centres, None],
                                    rows["y"][around] - rows["y"][centres, None], ok)
    lat = _lateral_by_rule(rows, index, task, centres, lane_known, fut_heading, fut_valid,
                           theta)
    return labels_lib.keep_if_standing(lat, path_m=path_m, min_path_m=task.min_path_m)


def _lateral_by_rule(rows: Rows, index: _RowIndex, task: TaskSpec, centres, lane_known,
                     fut_heading, fut_valid, theta) -> np.ndarray:
    """The lateral rule of the task (labels.py), before the standing rule."""
    if not task.highway:
        last = np.where(fut_valid.any(-1), fut_valid.shape[1] - 1 -
                        np.argmax(fut_valid[:, ::-1], -1), 0)
        end_heading = fut_heading[np.arange(len(centres)), last]
        change = wrap_angle(end_heading.astype(np.float64) - theta)
        change = np.where(fut_valid.any(-1), change, 0.0)
        return labels_lib.lateral_from_heading(heading_change_rad=change,
                                               turn_deg=task.turn_deg)
    span = int(round(task.lane_window_s * task.rate_hz))
    # The rows +-4 s away, clamped to the track's ends as CS-LSTM does; by time step (a
    # binary search on (track, step)), so a gap in the track does not stretch the span.
    comp = index.composite
    later = np.minimum(np.searchsorted(comp, comp[centres] + span, "right") - 1,
                       index.last[centres])
    earlier = np.maximum(np.searchsorted(comp, comp[centres] - span, "left"),
                         index.first[centres])
    lane, sign = rows["lane"], rows["lane_sign"]
    lane_now = lane[centres]
    # Rows of unknown lane (a CS-LSTM import's first 3 s and last frames) say nothing:
    # use the last known lane in (t0, t0 + 4 s] and the first known one in [t0 - 4 s, t0).
    k_later = index.prev_known[later]
    k_earlier = index.next_known[earlier]
    lane_later = np.where(k_later >= centres, lane[np.maximum(k_later, 0)], lane_now)
    lane_earlier = np.where(k_earlier <= centres,
                            lane[np.minimum(k_earlier, len(lane) - 1)], lane_now)
    by_lane = labels_lib.lateral_from_lanes(
        lane_now=lane_now, lane_later=lane_later, lane_earlier=lane_earlier,
        lane_sign=sign[centres])
    # Highway world frame: +y is left, so displacement to the right is -dy.
    by_offset = labels_lib.lateral_from_offsets(
        right_later_m=-(rows["y"][later] - rows["y"][centres]),
        right_earlier_m=-(rows["y"][centres] - rows["y"][earlier]))
    return np.where(lane_known, by_lane, by_offset).astype(np.int8)


def label_counts(windows: dict[str, np.ndarray]) -> dict[str, dict[str, int]]:
    """Histogram of lateral and longitudinal labels, by name (for meta.json)."""
    return {
        "lat": {n: int((windows["lat"] == i).sum()) for i, n in enumerate(LATERAL)},
        "lon": {n: int((windows["lon"] == i).sum()) for i, n in enumerate(LONGITUDINAL)},
    }


def split_windows(windows: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """{split name: windows of that split}."""
    masks = {name: windows["split"] == i for i, name in enumerate(SPLITS)}
    return {name: {k: v[m] for k, v in windows.items()} for name, m in masks.items()}
