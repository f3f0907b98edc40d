"""Issue 14 item 3 fixtures: ApolloScape files whose heading column is wrong where agents
are slow (and often where they move), with standing agents that jitter by centimetres.

`faulty_apollo(path, sumo=...)` writes one ApolloScape prediction file and returns the
ground truth of every row (`Truth`). Its agents:

* with `sumo`: the SUMO urban crossing (`simulate.simulate_urban`, 2 Hz, cars waiting at
  red lights, pedestrians waiting to cross), true headings from SUMO's angles;
* always: hand-made agents around x = 1000 m (far from the SUMO map): parked cars and
  standing pedestrians that never move, cars that drive, park and drive off (straight,
  or turning left as they leave), pedestrians that walk, stand and walk on at 90 deg.

Faults written into the file, as measured on real ApolloScape files (issue 14):

* heading column: rows slower than `SLOW_MPS` (2 m/s) get a uniformly random angle;
  faster rows get the true heading (+- 3 deg noise) for `RIGHT_SHARE` (34 %) of the rows
  and a random angle for the others;
* standing rows (true speed below 0.05 m/s) get Gaussian position jitter of `jitter_m`
  (3 cm) per axis, independently per row.

`window_metrics(windows, truth)` gives the numbers of the issue for windows made from
such a file (fraction of standing targets labelled left/right, fraction of moving
windows whose history is not behind the target, agreement of moving targets' labels with
the true heading change, frame error of standing targets).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import numpy as np
import pandas as pd

from cotdrive_jax.data import labels as L
from cotdrive_jax.data.tracks import AgentType, wrap_angle

RATE_HZ = 2.0
SLOW_MPS = 2.0  # the column is random below this speed
RIGHT_SHARE = 0.34  # share of faster rows whose column is right
STANDING_MPS = 0.05  # rows slower than this jitter
JITTER_M = 0.03
MIN_PATH_M = 1.0  # a target whose history and future stay within this of t0 is standing
TURN_DEG = 30.0
SYNTH_X0 = 1000.0  # hand-made agents live east of here (the SUMO map is +-150 m)
APOLLO_TYPE = {int(AgentType.CAR): 1, int(AgentType.TRUCK): 2, int(AgentType.BUS): 2,
               int(AgentType.PEDESTRIAN): 3, int(AgentType.BICYCLE): 4,
               int(AgentType.MOTORCYCLE): 4, int(AgentType.UNKNOWN): 5}


@functools.lru_cache(maxsize=2)
def sumo_urban(minutes: float = 2.0, seed: int = 3):
    """The SUMO urban table (cached: one simulation per process and arguments)."""
    from cotdrive_jax.data import simulate as S

    return S.simulate_urban(minutes, seed, progress=False)


@dataclasses.dataclass
class Truth:
    """Per written row: agent, frame, true x/y/heading/speed, the written x/y/column, and
    `last_moving`: the true heading at the last row (at or before this one) where the
    agent moved at >= 0.5 m/s (the first such row's where it had not moved yet; NaN for
    agents that never move)."""

    rows: pd.DataFrame

    def __post_init__(self):
        self.rows = self.rows.sort_values(["agent", "frame"], kind="stable").reset_index(
            drop=True)
        self._key = (self.rows["agent"].to_numpy(np.int64) << 32) + self.rows[
            "frame"].to_numpy(np.int64)

    def at(self, agent, frame, column: str) -> np.ndarray:
        """Values of `column` at (agent, frame) pairs (NaN where there is no such row)."""
        key = (np.asarray(agent, np.int64) << 32) + np.asarray(frame, np.int64)
        pos = np.clip(np.searchsorted(self._key, key), 0, len(self._key) - 1)
        vals = self.rows[column].to_numpy(np.float64)[pos]
        return np.where(self._key[pos] == key, vals, np.nan)


def _track(agent, otype, x, y, heading, speed, length, width) -> pd.DataFrame:
    n = len(x)
    return pd.DataFrame({"agent": agent, "frame": 1 + np.arange(n), "otype": otype,
                         "x": x, "y": y, "heading": wrap_angle(heading), "speed": speed,
                         "length": length, "width": width})


def _drive(segments, x0, y0, h0, rate=RATE_HZ):
    """Positions, headings and speeds at `rate` of (duration s, speed m/s, turn rad over the
    segment) segments, starting at (x0, y0) heading h0."""
    xs, ys, hs, vs = [], [], [], []
    x, y, h = x0, y0, h0
    for dur, v, turn in segments:
        k = int(round(dur * rate))
        for _ in range(k):
            xs.append(x), ys.append(y), hs.append(h), vs.append(v)
            h_next = h + turn / k
            hm = 0.5 * (h + h_next)
            x, y, h = x + v * np.cos(hm) / rate, y + v * np.sin(hm) / rate, h_next
    return np.array(xs), np.array(ys), np.array(hs), np.array(vs)


def synthetic_agents(n_frames: int, rng: np.random.Generator, first_id: int = 100_000,
                     rate: float = RATE_HZ) -> list[pd.DataFrame]:
    """Hand-made agents (see the module docstring), true values, `rate` frames a second."""
    out, aid = [], first_id
    dur = n_frames / rate
    for k in range(8):  # parked cars and standing pedestrians: never move
        h = rng.uniform(-np.pi, np.pi)
        car = k % 2 == 0
        x = np.full(n_frames, SYNTH_X0 + 20.0 * k)
        out.append(_track(aid, int(AgentType.CAR if car else AgentType.PEDESTRIAN), x,
                          np.full(n_frames, 0.0), np.full(n_frames, h),
                          np.zeros(n_frames), 4.5 if car else 0.5, 1.8 if car else 0.5))
        aid += 1
    for k in range(8):  # drive 8 s, park, drive off (straight or turning left)
        h = rng.uniform(-np.pi, np.pi)
        stand = dur - 8.0 - 8.0
        turn = np.pi / 2 if k % 2 else 0.0
        x, y, hh, v = _drive([(6.0, 6.0, 0.0), (2.0, 2.0, 0.0), (stand, 0.0, 0.0),
                              (2.0, 3.0, turn), (6.0, 6.0, 0.0)],
                             SYNTH_X0 + 20.0 * k, 100.0, h, rate)
        out.append(_track(aid, int(AgentType.CAR), x[:n_frames], y[:n_frames],
                          hh[:n_frames], v[:n_frames], 4.5, 1.8))
        aid += 1
    for k in range(8):  # walk 10 s, stand, walk on at 90 deg to the left or right
        h = rng.uniform(-np.pi, np.pi)
        stand = dur - 10.0 - 10.0
        side = np.pi / 2 if k % 2 else -np.pi / 2
        x, y, hh, v = _drive([(10.0, 1.4, 0.0), (stand, 0.0, 0.0)],
                             SYNTH_X0 + 20.0 * k, 300.0, h, rate)
        x2, y2, hh2, v2 = _drive([(10.0, 1.4, 0.0)], x[-1], y[-1], h + side, rate)
        out.append(_track(aid, int(AgentType.PEDESTRIAN), np.r_[x, x2][:n_frames],
                          np.r_[y, y2][:n_frames], np.r_[hh, hh2][:n_frames],
                          np.r_[v, v2][:n_frames], 0.5, 0.5))
        aid += 1
    return out


def _last_moving(df: pd.DataFrame, min_speed: float = 0.5) -> np.ndarray:
    """True heading at the last row with speed >= min_speed, per row (backfilled)."""
    agent = df["agent"].to_numpy()
    h = df["heading"].to_numpy(np.float64)
    moving = df["speed"].to_numpy() >= min_speed
    idx = np.arange(len(df))
    first = np.r_[0, np.flatnonzero(agent[1:] != agent[:-1]) + 1]
    start = np.repeat(first, np.diff(np.r_[first, len(df)]))
    prev = np.maximum.accumulate(np.where(moving, idx, -1))
    nxt = np.minimum.accumulate(np.where(moving, idx, len(df))[::-1])[::-1]
    end = np.repeat(np.r_[first[1:], len(df)] - 1, np.diff(np.r_[first, len(df)]))
    out = np.full(len(df), np.nan)
    use_prev = prev >= start
    out[use_prev] = h[prev[use_prev]]
    use_next = ~use_prev & (nxt <= end)
    out[use_next] = h[nxt[use_next]]
    return out


def faulty_apollo(path: str | Path, *, sumo: bool = True, minutes: float = 2.0,
                  seed: int = 3, jitter_m: float = JITTER_M, rng_seed: int = 0,
                  rate: float = RATE_HZ) -> Truth:
    """Write the faulty ApolloScape file at `path`; return the truth of its rows.

    `rate` (Hz) is for the hand-made agents only (SUMO's crossing is recorded at 2 Hz);
    read the file back with `frame_rate=rate`.
    """
    if sumo and rate != RATE_HZ:
        raise ValueError("the SUMO crossing is recorded at 2 Hz")
    rng = np.random.default_rng(rng_seed)
    parts = []
    n_frames = int(round(minutes * 60 * rate))
    if sumo:
        t = sumo_urban(minutes, seed)
        parts.append(pd.DataFrame({
            "agent": t["agent"], "frame": t["frame"], "otype": t["agent_type"],
            "x": t["x"], "y": t["y"], "heading": wrap_angle(t["heading"].astype(np.float64)),
            "speed": t["speed"].astype(np.float64), "length": t["length"],
            "width": t["width"]}))
        n_frames = int(t["frame"].max())
    parts += synthetic_agents(n_frames, rng, rate=rate)
    df = pd.concat(parts, ignore_index=True).sort_values(["agent", "frame"],
                                                         kind="stable").reset_index(drop=True)
    n = len(df)
    speed = df["speed"].to_numpy()
    true_h = df["heading"].to_numpy()
    right = (speed >= SLOW_MPS) & (rng.random(n) < RIGHT_SHARE)
    column = np.where(right, true_h + np.deg2rad(3.0) * rng.standard_normal(n),
                      rng.uniform(-np.pi, np.pi, n))
    standing = speed < STANDING_MPS
    jx = np.where(standing, jitter_m * rng.standard_normal(n), 0.0)
    jy = np.where(standing, jitter_m * rng.standard_normal(n), 0.0)
    df["x_file"] = df["x"] + jx
    df["y_file"] = df["y"] + jy
    df["column"] = wrap_angle(column)
    df["last_moving"] = _last_moving(df)
    otype = np.array([APOLLO_TYPE.get(int(a), 5) for a in df["otype"]])
    out = pd.DataFrame({
        "frame_id": df["frame"].astype(np.int64), "object_id": df["agent"].astype(np.int64),
        "object_type": otype, "x": np.round(df["x_file"], 4), "y": np.round(df["y_file"], 4),
        "z": 0.0, "length": df["length"].round(3), "width": df["width"].round(3),
        "height": 1.5, "heading": np.round(df["column"], 5)})
    out = out.sort_values(["frame_id", "object_id"], kind="stable")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    out.to_csv(p, sep=" ", header=False, index=False)
    return Truth(df)


def path_extent(w: dict, *, history: bool = True, future: bool = True) -> np.ndarray:
    """Farthest valid target point of the window's history and/or future from t0 (m)."""
    ext = np.zeros(len(w["lat"]))
    if history:
        d = np.hypot(w["hist"][:, 0, :, 0], w["hist"][:, 0, :, 1])
        ext = np.maximum(ext, np.where(w["hist_valid"][:, 0], d, 0.0).max(-1))
    if future:
        d = np.hypot(w["fut"][..., 0], w["fut"][..., 1])
        ext = np.maximum(ext, np.where(w["fut_valid"], d, 0.0).max(-1))
    return ext


def mean_hist_y(w: dict) -> np.ndarray:
    """Mean forward coordinate of the target's valid history points before t0."""
    valid = w["hist_valid"][:, 0, :-1]
    y = w["hist"][:, 0, :-1, 1]
    return np.where(valid, y, 0.0).sum(-1) / np.maximum(valid.sum(-1), 1)


def true_labels(w: dict, truth: Truth, frames_per_step: int = 1) -> np.ndarray:
    """The urban rule on the TRUE headings at t0 and at the last valid future step
    (`frames_per_step` source frames per task step)."""
    fv = w["fut_valid"]
    last = fv.shape[1] - 1 - np.argmax(fv[:, ::-1], -1)  # 0-based future index
    h0 = truth.at(w["agent_id"], w["frame"], "heading")
    h1 = truth.at(w["agent_id"], w["frame"] + (last + 1) * frames_per_step, "heading")
    return L.lateral_from_heading(heading_change_rad=wrap_angle(h1 - h0), turn_deg=TURN_DEG)


def window_metrics(w: dict, truth: Truth, *, min_path_m: float = MIN_PATH_M,
                   frames_per_step: int = 1) -> dict:
    """The issue's numbers (fractions in [0, 1]; counts as ints)."""
    ext = path_extent(w)
    standing = ext < min_path_m
    moved_hist = path_extent(w, future=False) >= min_path_m
    turn = w["lat"] != L.KEEP
    column = truth.at(w["agent_id"], w["frame"], "column")
    from_column = np.abs(wrap_angle(w["theta"] - column)) < 1e-3
    agree = true_labels(w, truth, frames_per_step) == w["lat"]
    last_moving = truth.at(w["agent_id"], w["frame"], "last_moving")
    has_moved = standing & np.isfinite(last_moving)
    frame_err = np.rad2deg(np.abs(wrap_angle(w["theta"][has_moved] - last_moving[has_moved])))
    return {
        "windows": int(len(ext)),
        "standing": int(standing.sum()),
        "standing_turn": float(turn[standing].mean()) if standing.any() else 0.0,
        "turns_standing": float(standing[turn].mean()) if turn.any() else 0.0,
        "theta_from_column": float(from_column.mean()),
        "moving_hist": int(moved_hist.sum()),
        "moving_hist_not_behind": float((mean_hist_y(w)[moved_hist] >= 0).mean()),
        "column_moving_hist_not_behind": float(
            (mean_hist_y(w)[moved_hist & from_column] >= 0).mean())
        if (moved_hist & from_column).any() else 0.0,
        "moving_label_agree": float(agree[~standing].mean()),
        "standing_frame_err_deg_p50": float(np.median(frame_err)) if len(frame_err) else 0.0,
        "standing_frame_err_deg_max": float(frame_err.max()) if len(frame_err) else 0.0,
        "standing_frame_within_10deg": float((frame_err < 10).mean()) if len(frame_err)
        else 1.0,
    }
