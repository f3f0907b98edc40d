"""The one track table every reader produces and everything downstream reads.

A `TrackTable` is columnar: one numpy array per field, one row per (recording, agent,
frame), sorted by (recording, agent, frame). Units are SI throughout: metres, seconds,
radians, m/s, m/s^2.

World frame (per recording): right-handed, metres. Highway readers normalise every track
to one direction of travel, +x, with +y to the left of the driver, so both highD driving
directions (and NGSIM, SUMO) look the same downstream. Urban sources keep their map frame.

Lanes: `lane` is the source's lane id (-1 where unknown) and `lane_sign` says which way
the ids count for that row: +1 when a larger id is further to the driver's right (NGSIM,
CS-LSTM, highD lower carriageway), -1 when a larger id is further left (highD upper
carriageway, SUMO lane index), 0 where lanes are unknown. Labels use
`(lane_later - lane_now) * lane_sign > 0` for "moved right".

Headings (`motion_heading`, through `derive_kinematics(..., heading=column)`; every
reader goes through it, with the source's own heading column where it has one: highD's
velocity direction, CommonRoad's orientation, ApolloScape's heading, none for NGSIM and
CS-LSTM .mat): a heading follows the path. An agent moves at a row where its
displacement over a 1 s window centred on the row (`MOVE_BASELINE_S`, at least one row
either side) is at least 0.5 m (`MIN_MOVE_M`), so a standing agent whose positions
jitter by a few centimetres does not (3 cm of jitter at 10 Hz gives central-difference
speeds of ~0.3 m/s, but ~4 cm of displacement over 1 s); there the heading is the
direction of that displacement, or the source's column where it agrees with it within
15 deg (`HEADING_AGREE_DEG`). Why not 30 deg: a column right only some of the time, as
ApolloScape's, still agrees by chance within 30 deg in 1/6 of its wrong rows, and those
errors of up to 30 deg flipped ~1 % of the moving targets' urban labels in a test
scene (~0.1 % at 15 deg), while a 1 s path of 0.5 m or more is itself good to a few
degrees (tests/heading_fixtures.py, 5 simulated minutes of the SUMO crossing). A
standing agent keeps its last moving heading (its first moving heading before it has
moved), so the frame of a window centred on it has its history behind it. The column
alone heads an agent that never moves (0 without one); a track that never moves 0.5 m
within 1 s but 0.5 m over its whole span (a crawler) heads along that displacement.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

import numpy as np


class AgentType(enum.IntEnum):
    """Agent classes shared by every source (stored as int8)."""

    UNKNOWN = 0
    CAR = 1
    TRUCK = 2
    BUS = 3
    MOTORCYCLE = 4
    BICYCLE = 5
    PEDESTRIAN = 6


# Per-type groups used by the urban metrics (WSADE weights: vehicle, pedestrian, bike).
VEHICLE_TYPES = (AgentType.CAR, AgentType.TRUCK, AgentType.BUS, AgentType.UNKNOWN)
BIKE_TYPES = (AgentType.MOTORCYCLE, AgentType.BICYCLE)
PEDESTRIAN_TYPES = (AgentType.PEDESTRIAN,)

# Column name -> dtype. Every column has one value per row.
COLUMNS: dict[str, Any] = {
    "recording": np.int32,  # recording id (highD file number, NGSIM file index, ...)
    "agent": np.int64,  # agent id, unique within a recording
    "frame": np.int64,  # frame number at the source rate
    "t": np.float64,  # seconds since the recording's start
    "x": np.float64,  # metres, world frame (see module docstring)
    "y": np.float64,  # metres
    "heading": np.float32,  # radians, counter-clockwise from +x
    "speed": np.float32,  # m/s, >= 0
    "accel": np.float32,  # m/s^2, signed, along the heading
    "lane": np.int32,  # source lane id, -1 unknown
    "lane_sign": np.int8,  # +1 ids grow to the right, -1 to the left, 0 unknown
    "agent_type": np.int8,  # AgentType
    "length": np.float32,  # metres, 0 unknown
    "width": np.float32,  # metres, 0 unknown
}

# Optional columns: filled with their default when a reader does not give them.
OPTIONAL_COLUMNS: dict[str, tuple[Any, int]] = {
    # Carriageway / direction group within a recording (highD drivingDirection). Agents
    # only count as neighbours of each other inside one (recording, direction): the two
    # highD carriageways are mirrored onto one direction of travel and must not mix.
    "direction": (np.int8, 0),
    # A published split to keep (index into tasks.SPLITS: 0 train, 1 val, 2 test), e.g.
    # the TrainSet/ValSet/TestSet of CS-LSTM .mat files; -1 = none, assign our own.
    "split": (np.int8, -1),
    # A published lateral maneuver label at this row (index into tasks.LATERAL), e.g.
    # column 7 of a CS-LSTM .mat `traj`; windows centred on the row take it as is.
    # -1 = none: the label is computed from lanes (labels.py).
    "lat_label": (np.int8, -1),
}


class TrackError(ValueError):
    """Bad input: the message names the file, and the row and column where known."""

    def __init__(self, message: str, *, path: Any = None, row: int | None = None,
                 column: str | None = None):
        where = []
        if path is not None:
            where.append(str(path))
        if row is not None:
            where.append(f"row {row}")
        if column is not None:
            where.append(f"column {column!r}")
        prefix = ", ".join(where)
        super().__init__(f"{prefix}: {message}" if prefix else message)
        self.path, self.row, self.column = path, row, column


@dataclasses.dataclass
class TrackTable:
    """Columnar tracks. `columns[name]` has shape (rows,), dtype `COLUMNS[name]`.

    meta holds per-table facts: `source` (str), `frame_rate` (Hz of `frame`),
    `lane_markings` where known ({recording: [world y of each lane line, metres]}, or for
    highD {recording: {"upper": [...], "lower": [...]}}, each carriageway's lines in the
    normalised frame of its own tracks), `skipped_tracks` (count) and anything a reader
    wants to keep (file names, units converted).
    """

    columns: dict[str, np.ndarray]
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        missing = [c for c in COLUMNS if c not in self.columns]
        if missing:
            raise ValueError(f"TrackTable is missing columns {missing}")
        n = len(self.columns["agent"])
        for name, (dtype, default) in OPTIONAL_COLUMNS.items():
            if name not in self.columns:
                self.columns[name] = np.full(n, default, dtype)
        for name, dtype in {**COLUMNS, **{k: v[0] for k, v in OPTIONAL_COLUMNS.items()}}.items():
            col = np.asarray(self.columns[name])
            if col.shape != (n,):
                raise ValueError(f"column {name!r} has shape {col.shape}, expected ({n},)")
            self.columns[name] = col.astype(dtype, copy=False)

    def __len__(self) -> int:
        return len(self.columns["agent"])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    @property
    def frame_rate(self) -> float:
        return float(self.meta["frame_rate"])

    def take(self, index: np.ndarray) -> TrackTable:
        """Rows `index` (bool mask or integer indices), same meta."""
        return TrackTable({k: v[index] for k, v in self.columns.items()}, dict(self.meta))

    def sorted(self) -> TrackTable:
        """Rows ordered by (recording, agent, frame), the order windows rely on."""
        if _is_sorted(self["recording"], self["agent"], self["frame"]):
            return self  # readers already emit sorted rows: skip the O(n log n) sort
        return self.take(np.lexsort((self["frame"], self["agent"], self["recording"])))

    def track_keys(self) -> np.ndarray:
        """One int64 key per row identifying its (recording, agent) track."""
        return track_key(self["recording"], self["agent"])

    def num_tracks(self) -> int:
        return len(np.unique(self.track_keys()))

    @staticmethod
    def concat(tables: list[TrackTable]) -> TrackTable:
        if not tables:
            raise ValueError("no track tables to concatenate")
        meta = dict(tables[0].meta)
        markings: dict = {}
        for t in tables:
            if t.frame_rate != tables[0].frame_rate:
                raise ValueError(
                    f"cannot concatenate tables at {t.frame_rate} Hz and "
                    f"{tables[0].frame_rate} Hz; resample first"
                )
            markings.update(t.meta.get("lane_markings", {}))
        if markings:
            meta["lane_markings"] = markings
        cols = {k: np.concatenate([t[k] for t in tables]) for k in tables[0].columns}
        return TrackTable(cols, meta).sorted()


def from_partial(columns: dict[str, np.ndarray], meta: dict[str, Any]) -> TrackTable:
    """Build a table from the columns a source has; derive or default the rest.

    Needs recording, agent, frame, x, y. `t` defaults to frame / frame_rate; heading,
    speed and accel are derived from positions per track where absent (central
    differences); lane defaults to -1 with lane_sign 0; type UNKNOWN; size 0.
    """
    for need in ("recording", "agent", "frame", "x", "y"):
        if need not in columns:
            raise ValueError(f"from_partial needs column {need!r}")
    n = len(columns["agent"])
    cols = dict(columns)
    cols.setdefault("t", np.asarray(cols["frame"], np.float64) / float(meta["frame_rate"]))
    cols.setdefault("lane", np.full(n, -1, np.int32))
    cols.setdefault("lane_sign", np.zeros(n, np.int8))
    cols.setdefault("agent_type", np.zeros(n, np.int8))
    cols.setdefault("length", np.zeros(n, np.float32))
    cols.setdefault("width", np.zeros(n, np.float32))
    # Sort first: kinematics are differences along each track.
    order = np.lexsort((cols["frame"], cols["agent"], cols["recording"]))
    cols = {k: np.asarray(v)[order] for k, v in cols.items()}
    need_kin = [k for k in ("heading", "speed", "accel") if k not in cols]
    if need_kin:
        derived = derive_kinematics(cols["recording"], cols["agent"], cols["t"], cols["x"],
                                    cols["y"])
        for k in need_kin:
            cols[k] = derived[k]
    return TrackTable(cols, dict(meta))


TRACK_KEY_BASE = 1 << 40  # agent ids stay below 2**40


def track_key(recording: np.ndarray, agent: np.ndarray) -> np.ndarray:
    """One int64 key per row for its (recording, agent) track; sorts like the pair."""
    return np.asarray(recording, np.int64) * TRACK_KEY_BASE + np.asarray(agent, np.int64)


def _is_sorted(rec: np.ndarray, agent: np.ndarray, frame: np.ndarray) -> bool:
    """Rows ordered by (recording, agent, frame), frames strictly increasing per track."""
    if len(rec) < 2:
        return True
    dr = np.diff(rec.astype(np.int64))
    da = np.diff(agent)
    df = np.diff(frame)
    return bool(np.all((dr > 0) | ((dr == 0) & ((da > 0) | ((da == 0) & (df > 0))))))


def track_bounds(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For rows sorted by track key: index of each row's track's first and last row."""
    n = len(keys)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    ends = np.r_[starts[1:], n] - 1
    track_of_row = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, n]))
    return starts[track_of_row], ends[track_of_row]


# The heading rule (module docstring, "Headings"); readers pass their heading column.
MOVE_BASELINE_S = 1.0  # "moving": displacement over at least this span of time ...
MIN_MOVE_M = 0.5  # ... of at least this many metres (0.5 m/s on average)
HEADING_AGREE_DEG = 15.0  # a source's heading counts where within this of the path's


def motion_heading(keys, t, x, y, *, column=None, baseline_s: float = MOVE_BASELINE_S,
                   min_move_m: float = MIN_MOVE_M,
                   agree_deg: float = HEADING_AGREE_DEG) -> tuple[np.ndarray, np.ndarray]:
    """(heading float32 rad, moving bool) per row by the heading rule (module docstring).

    Rows sorted by track key (`track_key`), then time. `column`: the source's own
    heading per row (rad, NaN where it has none), or None.

    1. Path heading: the direction of the displacement between the rows at the ends of
       a `baseline_s` window centred on the row (shifted to stay inside the track at its
       ends, at least one row either side, across gaps too). The row is moving where
       that displacement is at least `min_move_m`. A track with no moving row whose
       first-to-last displacement is at least `min_move_m` (a crawler) is moving
       throughout, along that displacement.
    2. Moving rows: the column where it is within `agree_deg` of the path heading, else
       the path heading.
    3. Standing rows hold the heading of the track's last moving row (of its first
       moving row before it has moved). A track that never moves keeps its column (0
       where it has none).
    """
    keys = np.asarray(keys)
    n = len(keys)
    if n == 0:
        return np.zeros(0, np.float32), np.zeros(0, bool)
    t = np.asarray(t, np.float64)
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    first, last = track_bounds(keys)
    idx = np.arange(n)
    # Window [lo_t, hi_t] of baseline_s around each row, kept inside its track.
    t_first, t_last = t[first], t[last]
    lo_t = np.clip(t - 0.5 * baseline_s, t_first, np.maximum(t_first, t_last - baseline_s))
    hi_t = np.minimum(lo_t + baseline_s, t_last)
    # Rows at the window ends: one search over (track, time - track start), a composite
    # float key whose tracks lie apart by more than any track's span.
    tid = np.cumsum(np.r_[True, keys[1:] != keys[:-1]]) - 1
    rel = t - t_first
    scale = float(rel.max()) + 2.0 * baseline_s + 10.0
    comp = tid * scale + rel
    tol = 1e-6 + 4.0 * float(np.spacing(np.abs(comp).max()))
    p = np.searchsorted(comp, tid * scale + (lo_t - t_first) - tol, "left")
    q = np.searchsorted(comp, tid * scale + (hi_t - t_first) + tol, "right") - 1
    p = np.clip(np.minimum(p, np.maximum(idx - 1, first)), first, idx)
    q = np.clip(np.maximum(q, np.minimum(idx + 1, last)), idx, last)
    dx, dy = x[q] - x[p], y[q] - y[p]
    moving = (q > p) & (np.hypot(dx, dy) >= min_move_m)
    path = np.arctan2(dy, dx)
    # Crawlers: no moving row, but the whole track moved.
    cx, cy = x[last] - x[first], y[last] - y[first]
    never = np.bincount(tid, moving, minlength=tid[-1] + 1)[tid] == 0
    crawl = never & (np.hypot(cx, cy) >= min_move_m)
    path = np.where(crawl, np.arctan2(cy, cx), path)
    moving = moving | crawl
    chosen = path
    fallback = np.zeros(n)
    if column is not None:
        col = np.asarray(column, np.float64)
        has = np.isfinite(col)
        col0 = np.where(has, col, 0.0)
        agrees = has & (np.abs(wrap_angle(col0 - path)) <= np.deg2rad(agree_deg))
        chosen = np.where(agrees, col0, path)
        fallback = col0
    # Hold through stops: the last moving row's heading, else the first moving row's.
    prev = np.maximum.accumulate(np.where(moving, idx, -1))
    nxt = np.minimum.accumulate(np.where(moving, idx, n)[::-1])[::-1]
    held = np.where(prev >= first, chosen[np.maximum(prev, 0)],
                    np.where(nxt <= last, chosen[np.minimum(nxt, n - 1)], fallback))
    heading = np.where(moving, chosen, held)
    return wrap_angle(heading).astype(np.float32), moving


def derive_kinematics(recording, agent, t, x, y, *, heading=None,
                      baseline_s: float = MOVE_BASELINE_S, min_move_m: float = MIN_MOVE_M,
                      agree_deg: float = HEADING_AGREE_DEG) -> dict:
    """Heading (rad), speed (m/s) and acceleration (m/s^2) from positions, per track.

    Rows must be sorted by (recording, agent, time). Speed and acceleration: central
    differences inside a track, one-sided at its ends; a single-row track gets zeros.
    Heading: the heading rule (`motion_heading`, module docstring) with the source's own
    heading column `heading` (rad, NaN where missing) where given, so a reader that has
    one passes it here: headings follow the path where the agent moves, the column only
    where it agrees with the path or where the agent never moves, and a standing agent
    keeps its last moving heading.
    """
    keys = track_key(recording, agent)
    vx = central_difference(keys, t, x)
    vy = central_difference(keys, t, y)
    speed = np.hypot(vx, vy)
    hd, _ = motion_heading(keys, t, x, y, column=heading, baseline_s=baseline_s,
                           min_move_m=min_move_m, agree_deg=agree_deg)
    accel = central_difference(keys, t, speed)
    return {
        "heading": hd,
        "speed": speed.astype(np.float32),
        "accel": accel.astype(np.float32),
    }


def central_difference(keys: np.ndarray, t: np.ndarray, v: np.ndarray) -> np.ndarray:
    """dv/dt per row (float64) for rows sorted by track key, then time: central inside
    a track, one-sided at its ends, 0 where the bracketing times do not increase."""
    first, last = track_bounds(np.asarray(keys))
    idx = np.arange(len(first))
    p, n = np.maximum(idx - 1, first), np.minimum(idx + 1, last)
    t = np.asarray(t, np.float64)
    v = np.asarray(v, np.float64)
    dt = t[n] - t[p]
    return np.where(dt > 0, (v[n] - v[p]) / np.where(dt > 0, dt, 1.0), 0.0)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi
