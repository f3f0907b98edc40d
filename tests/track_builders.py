"""Hand-built track tables for window, label and CS-LSTM export tests."""

from __future__ import annotations

import numpy as np

from cotdrive_jax.data.tracks import AgentType, TrackTable, from_partial

FT = 0.3048  # metres per foot (NGSIM's and CS-LSTM's unit)


def straight_track(agent, *, n, rate=10.0, x0=0.0, y0=0.0, speed=20.0, accel=0.0,
                   lane=1, lane_sign=1, recording=0, start_frame=0, direction=0,
                   lane_change_at=None, lane_to=None, heading=0.0):
    """A track moving along `heading` (world) with constant acceleration."""
    t = np.arange(n) / rate
    s = speed * t + 0.5 * accel * t**2
    v = np.maximum(speed + accel * t, 0.0)
    x = x0 + s * np.cos(heading)
    y = y0 + s * np.sin(heading)
    lanes = np.full(n, lane)
    if lane_change_at is not None:
        lanes[lane_change_at:] = lane_to
    return {
        "recording": np.full(n, recording),
        "agent": np.full(n, agent),
        "frame": start_frame + np.arange(n),
        "x": x,
        "y": y,
        "speed": v,
        "accel": np.full(n, accel),
        "heading": np.full(n, heading),
        "lane": lanes,
        "lane_sign": np.full(n, lane_sign),
        "agent_type": np.full(n, int(AgentType.CAR)),
        "length": np.full(n, 4.5),
        "width": np.full(n, 1.8),
        "direction": np.full(n, direction),
    }


def table_of(tracks, rate=10.0, **meta) -> TrackTable:
    cols = {k: np.concatenate([tr[k] for tr in tracks]) for k in tracks[0]}
    return from_partial(cols, {"frame_rate": rate, "source": "test", **meta})


def random_highway(seed=0, n_agents=60, n_frames=400, rate=10.0, recordings=2):
    """Many overlapping tracks with lane changes, speed changes and some gaps."""
    rng = np.random.default_rng(seed)
    tracks = []
    for a in range(n_agents):
        n = int(rng.integers(40, min(250, n_frames - 1)))
        start = int(rng.integers(0, n_frames - n))
        lane = int(rng.integers(1, 4))
        tr = straight_track(
            a + 1, n=n, rate=rate, x0=rng.uniform(0, 300), y0=-3.5 * lane,
            speed=rng.uniform(15, 35), accel=rng.uniform(-1.5, 1.5), lane=lane,
            lane_sign=1, recording=a % recordings, start_frame=start,
            direction=int(rng.integers(0, 2)),
            lane_change_at=int(rng.integers(1, n)) if rng.random() < 0.4 else None,
            lane_to=lane + 1)
        if rng.random() < 0.2:  # a gap of a few frames
            cut = int(rng.integers(5, n - 5))
            keep = np.ones(n, bool)
            keep[cut:cut + int(rng.integers(1, 4))] = False
            tr = {k: v[keep] for k, v in tr.items()}
        tracks.append(tr)
    return table_of(tracks, rate)


def synthetic_table(*, agent_offset: int = 0, recording: int = 1) -> TrackTable:
    """A 10 Hz three-lane platoon with lane changes both ways and a braking vehicle."""
    rng = np.random.default_rng(0)
    cols = {k: [] for k in ("recording", "agent", "frame", "x", "y", "lane")}
    specs = []  # (lane path, start frame, n, y0 ft, speed ft/s, brake)
    for i in range(14):
        lane = 1 + i % 3
        path = [lane]
        if i in (2, 7):
            path = [lane, lane - 1 if lane > 1 else lane + 1]
        if i == 9:
            path = [lane, lane + 1 if lane < 3 else lane - 1]
        specs.append((path, 10 + 4 * i, 110 + 3 * (i % 4), 25.0 * i, 55.0 + i, i == 4))
    for i, (path, start, n, y0, v, brake) in enumerate(specs):
        k = np.arange(n)
        speed = np.full(n, v)
        if brake:
            speed = np.where(k > 50, v * 0.4, v)
        ly = y0 + np.cumsum(speed) / 10.0
        lane = np.where(k < n // 2, path[0], path[-1])
        lx = 12.0 * (lane - 0.5) + rng.normal(0, 0.1, n)
        cols["recording"].append(np.full(n, recording))
        cols["agent"].append(np.full(n, i + 1 + agent_offset))
        cols["frame"].append(start + k)
        cols["x"].append(ly * FT)
        cols["y"].append(-lx * FT)
        cols["lane"].append(lane)
    c = {k: np.concatenate(v) for k, v in cols.items()}
    c["lane_sign"] = np.ones(len(c["agent"]), np.int8)
    return from_partial(c, {"source": "synthetic", "frame_rate": 10.0})
