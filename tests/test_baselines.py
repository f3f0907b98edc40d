"""Constant velocity: straight, lateral drift, history gaps, fallbacks, and the metric path."""

from __future__ import annotations

import numpy as np
import pytest

from cotdrive_jax import metrics
from cotdrive_jax.baselines import constant_velocity

DT = 0.2


def _hist(vx, vy, h=16, agents=3):
    """Target moving at (vx, vy) m/s ending at the origin at t0 (index h - 1)."""
    t = (np.arange(h) - (h - 1)) * DT
    hist = np.zeros((1, agents, h, 6), np.float32)
    hist[0, 0, :, 0] = vx * t
    hist[0, 0, :, 1] = vy * t
    hist[0, 0, :, 2] = np.arctan2(-vx, vy)  # heading 0 is +y, counter-clockwise positive
    hist[0, 0, :, 3] = np.hypot(vx, vy)
    hist[0, 1, :, :2] = 99.0  # a neighbour: ignored
    return hist, np.ones((1, agents, h), bool)


def _expected(vx, vy, t=25):
    k = np.arange(1, t + 1) * DT
    return np.stack([vx * k, vy * k], -1)[None]


def test_straight_and_lateral_drift():
    for vx, vy in [(0.0, 20.0), (0.5, 20.0), (-1.2, 8.0)]:
        hist, valid = _hist(vx, vy)
        pred = constant_velocity(hist=hist, hist_valid=valid, fut_steps=25, dt=DT)
        assert pred.shape == (1, 25, 2) and pred.dtype == np.float32
        np.testing.assert_allclose(pred, _expected(vx, vy), atol=1e-4)


def test_gap_in_history_and_last_point_before_t0():
    hist, valid = _hist(0.5, 20.0)
    valid[0, 0, 13:15] = False  # last two valid points: index 12 and 15
    hist[0, 0, 13:15] = 0.0
    pred = constant_velocity(hist=hist, hist_valid=valid, fut_steps=25, dt=DT)
    np.testing.assert_allclose(pred, _expected(0.5, 20.0), atol=1e-4)
    valid[0, 0, 15] = False  # t0 itself missing: extrapolate from index 12 across the gap
    hist[0, 0, 15] = 0.0
    pred = constant_velocity(hist=hist[:, 0], hist_valid=valid[:, 0], fut_steps=25, dt=DT)
    np.testing.assert_allclose(pred, _expected(0.5, 20.0), atol=1e-4)


def test_single_point_uses_speed_along_heading_and_empty_history_stays():
    hist, valid = _hist(-3.0, 4.0)
    valid[0, 0, :15] = False
    pred = constant_velocity(hist=hist, hist_valid=valid, fut_steps=25, dt=DT)
    np.testing.assert_allclose(pred, _expected(-3.0, 4.0), atol=1e-4)
    valid[0, 0] = False
    pred = constant_velocity(hist=hist, hist_valid=valid, fut_steps=25, dt=DT)
    np.testing.assert_array_equal(pred, 0.0)


def test_runs_through_the_same_metric_code():
    hist, valid = _hist(0.5, 20.0)
    pred = constant_velocity(hist=hist, hist_valid=valid, fut_steps=25, dt=DT)
    fut = _expected(0.5, 20.0) + np.array([1.0, 0.0])  # 1 m off laterally everywhere
    m = metrics.ForecastMetrics(rate_hz=1 / DT, fut_steps=25)
    m.update(pred=pred, fut=fut, fut_valid=np.ones((1, 25), bool))
    r = m.result()
    assert r["rmse_avg"] == pytest.approx(1.0, abs=1e-4)
    assert r["rmse_5s"] == pytest.approx(1.0, abs=1e-4)
