"""Constant-velocity baseline (docs/design.md section 6), scored by the same metric code.

Rule (ours): the target's velocity is the displacement between its last two valid history
points divided by the time between them ((step gap) * dt), so a gap in the history is
handled and lateral drift is kept (x and y separately). The future is the last valid
position moved on at that velocity: pred_k = p_last + v * (H - 1 - i_last + k + 1) * dt,
k = 0 .. fut_steps - 1 (future step k lies k + 1 steps after t0). Only positions are used,
so nothing from after t0 leaks in (the speed feature may come from a central difference).
Fallbacks: one valid point -> its speed feature along its heading (target frame:
heading 0 is +y, counter-clockwise positive, so the direction is (-sin h, cos h));
no valid point -> zeros (the origin is the target at t0).
Target frame, metres; numpy in, numpy out (float32).
"""

from __future__ import annotations

import numpy as np


def constant_velocity(*, hist, hist_valid, fut_steps: int, dt: float) -> np.ndarray:
    """hist (B, A, H, F) with the target at agent 0, or (B, H, F) of the target alone
    (features as tasks.FEATURES: x, y, heading, speed, ...); hist_valid (B, A, H) or
    (B, H) bool; dt seconds per step. Returns (B, fut_steps, 2) x, y in metres."""
    hist = np.asarray(hist, np.float64)
    valid = np.asarray(hist_valid, bool)
    if hist.ndim == 4:
        hist, valid = hist[:, 0], valid[:, 0]
    b, h = valid.shape
    steps = np.arange(h)
    masked = np.where(valid, steps, -1)
    last = masked.max(-1)  # (B,) -1 where no valid point
    prev = np.where(valid & (steps < last[:, None]), steps, -1).max(-1)
    rows = np.arange(b)
    p_last = hist[rows, np.maximum(last, 0), :2]
    p_prev = hist[rows, np.maximum(prev, 0), :2]
    gap = np.maximum(last - prev, 1) * dt
    v_diff = (p_last - p_prev) / gap[:, None]
    heading = hist[rows, np.maximum(last, 0), 2]
    speed = hist[rows, np.maximum(last, 0), 3]
    v_feat = speed[:, None] * np.stack([-np.sin(heading), np.cos(heading)], -1)
    v = np.where((prev >= 0)[:, None], v_diff, v_feat)
    v = np.where((last >= 0)[:, None], v, 0.0)
    p_last = np.where((last >= 0)[:, None], p_last, 0.0)
    ahead = (h - 1 - np.maximum(last, 0))[:, None] + np.arange(1, fut_steps + 1)[None]
    pred = p_last[:, None, :] + v[:, None, :] * (ahead * dt)[..., None]
    return pred.astype(np.float32)
