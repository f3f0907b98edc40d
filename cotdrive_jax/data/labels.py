"""Maneuver labels (docs/design.md section 2), vectorised over windows.

Lateral, highway (CS-LSTM `preprocess_data.m`): compare the target's lane at t0 with
its lane `lane_window_s` (4 s) later and earlier, each clamped to the track's ends.
Moving right in either half makes the window "right", else moving left makes it "left",
else "keep". Lane ids count differently per source; `lane_sign` (tracks.py) says which
way, so "right" is `(lane_later - lane_now) * lane_sign > 0`:
    NGSIM / CS-LSTM .mat: ids grow to the right (lane 1 is the median lane), sign +1.
    highD lower carriageway (drivingDirection 2): ids grow to the right, sign +1.
    highD upper carriageway (drivingDirection 1): ids grow to the left, sign -1.
    SUMO lane index: 0 is the rightmost lane, ids grow to the left, sign -1.
Where a highway source has no lanes, the lateral displacement over the same span beyond
half a lane (1.75 m) stands in for a lane change.

Lateral, urban: the heading change from t0 to the last valid future step beyond
`turn_deg` (30 deg): counter-clockwise is a left turn. Headings follow the path, and a
standing agent keeps its last moving heading (tracks.py, "Headings").

Lateral, standing targets (both rules): a target that stays within `min_path_m` (1 m)
of its t0 position over every valid point of the window's history and future
(`path_extent`) is "keep" (`keep_if_standing`), whatever its lanes or headings say. An
agent that does not move makes no maneuver, and its headings (a file's column, or a
held one) and lateral offsets carry only noise: on real ApolloScape files 48 % of such
targets were labelled left or right, 42 % of all turn labels. Why the extent, not the
summed path length: position jitter adds up along a path (3 cm of jitter sums to ~2 m
over the 41 points of a highway window) but not in the farthest point. Why history and
future, not the future alone: the highway rule looks 4 s back as well (a lane change
just made is "left"/"right" though the future is straight), so only a target that
stands over the whole window is surely without a maneuver; for the urban rule a target
moving in its history only ends at its last moving heading, which the heading change
from t0 measures (near zero for a straight stop) anyway. 1 m: a walking pedestrian
covers it within a second, 3 cm of jitter reaches it never.

Longitudinal (STDAN thresholds): ratio of the mean speed over the valid future steps to
the mean speed over the valid history steps (floored at `min_speed_mps` so a standing
agent has a defined ratio): < 0.8 decelerate, > 1.25 accelerate, else keep.
"""

from __future__ import annotations

import numpy as np

HALF_LANE_M = 1.75

KEEP, LEFT, RIGHT = 0, 1, 2
LON_KEEP, DECELERATE, ACCELERATE = 0, 1, 2


def lateral_from_lanes(*, lane_now, lane_later, lane_earlier, lane_sign) -> np.ndarray:
    """CS-LSTM's rule; all arguments (windows,) ints; returns int8 in LATERAL order."""
    d_fut = (lane_later.astype(np.int64) - lane_now) * lane_sign
    d_past = (lane_now.astype(np.int64) - lane_earlier) * lane_sign
    right = (d_fut > 0) | (d_past > 0)
    left = ~right & ((d_fut < 0) | (d_past < 0))
    return np.where(right, RIGHT, np.where(left, LEFT, KEEP)).astype(np.int8)


def lateral_from_offsets(*, right_later_m, right_earlier_m) -> np.ndarray:
    """Lane-free fallback: displacement to the right (metres) over +-4 s vs half a lane."""
    right = (right_later_m > HALF_LANE_M) | (right_earlier_m > HALF_LANE_M)
    left = ~right & ((right_later_m < -HALF_LANE_M) | (right_earlier_m < -HALF_LANE_M))
    return np.where(right, RIGHT, np.where(left, LEFT, KEEP)).astype(np.int8)


def lateral_from_heading(*, heading_change_rad, turn_deg: float) -> np.ndarray:
    """Urban rule: heading change (rad, CCW positive) beyond +-turn_deg is a turn."""
    limit = np.deg2rad(turn_deg)
    return np.where(heading_change_rad > limit, LEFT,
                    np.where(heading_change_rad < -limit, RIGHT, KEEP)).astype(np.int8)


def path_extent(dx, dy, valid) -> np.ndarray:
    """Farthest valid point from t0 (metres): dx, dy (windows, steps) offsets from the
    target's t0 position over its history and future, valid (windows, steps) bool."""
    d = np.hypot(np.asarray(dx, np.float64), np.asarray(dy, np.float64))
    return np.where(valid, d, 0.0).max(-1, initial=0.0)


def keep_if_standing(lat, *, path_m, min_path_m: float) -> np.ndarray:
    """Lateral labels `lat`, "keep" where the target's `path_extent` is below min_path_m."""
    return np.where(np.asarray(path_m) < min_path_m, KEEP, lat).astype(np.int8)


def longitudinal(*, hist_speed, hist_valid, fut_speed, fut_valid, decel_ratio: float,
                 accel_ratio: float, min_speed_mps: float) -> np.ndarray:
    """Speed-ratio rule. Speeds m/s, shapes (windows, steps) with bool masks."""
    v_hist = _masked_mean(hist_speed, hist_valid)
    v_fut = _masked_mean(fut_speed, fut_valid)
    ratio = v_fut / np.maximum(v_hist, min_speed_mps)
    # A standing agent that stays standing keeps its (zero) speed.
    both_slow = (v_hist < min_speed_mps) & (v_fut < min_speed_mps)
    ratio = np.where(both_slow, 1.0, ratio)
    return np.where(ratio < decel_ratio, DECELERATE,
                    np.where(ratio > accel_ratio, ACCELERATE, LON_KEEP)).astype(np.int8)


def collapse_longitudinal(lon: np.ndarray, num_lon: int) -> np.ndarray:
    """num_lon=3: as stored; num_lon=2: CS-LSTM's (normal, braking), accelerate -> normal."""
    if num_lon == 3:
        return lon
    if num_lon == 2:
        return np.where(lon == DECELERATE, 1, 0).astype(np.int8)
    raise ValueError(f"num_lon must be 2 or 3, got {num_lon}")


def _masked_mean(v, valid):
    valid = valid.astype(np.float64)
    return (np.where(valid > 0, v, 0.0).sum(-1)) / np.maximum(valid.sum(-1), 1.0)
