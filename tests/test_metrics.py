"""Metrics on hand-computed cases: RMSE horizons, masks, argmax mode, min-of-k, MR, WSADE."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cotdrive_jax import metrics
from cotdrive_jax.data.tasks import get_task
from cotdrive_jax.data.tracks import AgentType


def test_horizon_steps_follow_the_task_rate():
    hw = metrics.ForecastMetrics(get_task("highway"))
    assert hw.horizons_s == (1.0, 2.0, 3.0, 4.0, 5.0)
    np.testing.assert_array_equal(hw.horizon_index, [4, 9, 14, 19, 24])
    urban = metrics.ForecastMetrics(get_task("urban"))
    np.testing.assert_array_equal(urban.horizon_index, [1, 3, 5])
    with pytest.raises(ValueError):
        metrics.ForecastMetrics(rate_hz=2.0, fut_steps=6, horizons_s=(0.7,))


def test_rmse_per_horizon_counts_only_valid_windows():
    m = metrics.ForecastMetrics(rate_hz=2.0, fut_steps=4)  # horizons 1 s, 2 s: index 1, 3
    pred = np.zeros((3, 4, 2))
    fut = np.zeros((3, 4, 2))
    fut[0, 1] = [3.0, 0.0]
    fut[1, 1] = [0.0, 4.0]
    fut[2, 1] = [100.0, 0.0]  # masked at 1 s
    fut[:, 3] = [[1.0, 0.0], [0.0, 0.0], [0.0, 2.0]]
    valid = np.ones((3, 4), bool)
    valid[2, 1] = False
    m.update(pred=pred, fut=fut, fut_valid=valid)
    r = m.result()
    assert r["rmse_1s"] == pytest.approx(math.sqrt((9 + 16) / 2))
    assert r["rmse_2s"] == pytest.approx(math.sqrt((1 + 0 + 4) / 3))
    assert r["count_1s"] == 2 and r["count_2s"] == 3
    assert r["rmse_avg"] == pytest.approx((r["rmse_1s"] + r["rmse_2s"]) / 2)


def test_ade_fde_with_masked_steps_and_padding_windows():
    m = metrics.ForecastMetrics(rate_hz=1.0, fut_steps=4)
    pred = np.zeros((3, 4, 2))
    fut = np.zeros((3, 4, 2))
    fut[0, :, 0] = [1.0, 2.0, 3.0, 50.0]
    valid = np.array([[1, 1, 1, 0], [1, 1, 1, 1], [0, 0, 0, 0]], bool)
    fut[1, :, 1] = [0.0, 0.0, 0.0, 4.0]
    fut[2] = np.nan  # padding window: ignored everywhere
    m.update(pred=pred, fut=fut, fut_valid=valid)
    r = m.result()
    assert r["num_windows"] == 2
    assert r["ade"] == pytest.approx((2.0 + 1.0) / 2)  # window 0: mean(1,2,3); window 1: 4/4
    assert r["fde"] == pytest.approx((3.0 + 4.0) / 2)  # window 0's last valid step is 3
    assert all(v is None or np.isfinite(v) for v in r.values())


def test_argmax_mode_not_the_ground_truth_mode():
    traj = np.zeros((1, 2, 3, 5), np.float32)
    traj[0, 0, :, 1] = [1.0, 2.0, 3.0]  # mode 0 = the true maneuver, exact
    traj[0, 1, :, 0] = 1.0  # mode 1: wrong by 1 m laterally at every step
    traj[0, 1, :, 1] = [1.0, 2.0, 3.0]
    log_p = np.log(np.array([[0.2, 0.8]], np.float32))
    fut = traj[:, 0, :, :2].copy()
    pred = np.asarray(metrics.most_probable_trajectory(traj=traj, mode_log_prob=log_p))
    np.testing.assert_allclose(pred, traj[:, 1, :, :2])
    m = metrics.ForecastMetrics(rate_hz=1.0, fut_steps=3)
    m.update_outputs(outputs={"traj": traj, "mode_log_prob": log_p},
                     batch={"fut": fut, "fut_valid": np.ones((1, 3), bool)}, k=2)
    r = m.result()
    assert r["ade"] == pytest.approx(1.0) and r["rmse_3s"] == pytest.approx(1.0)
    assert r["minade_2"] == pytest.approx(0.0)


def test_top_k_order_and_cap():
    traj = np.arange(4, dtype=np.float32)[None, :, None, None] * np.ones((1, 4, 2, 5))
    log_p = np.log(np.array([[0.1, 0.4, 0.2, 0.3]]))
    top = np.asarray(metrics.top_k_trajectories(traj=traj, mode_log_prob=log_p, k=3))
    np.testing.assert_array_equal(top[0, :, 0, 0], [1, 3, 2])
    assert metrics.top_k_trajectories(traj=traj, mode_log_prob=log_p, k=9).shape == (1, 4, 2, 2)


def test_min_ade_and_min_fde_choose_different_modes_and_miss_rate():
    fut = np.zeros((2, 4, 2))
    modes = np.zeros((2, 2, 4, 2))
    modes[0, 0, :, 0] = [0.0, 0.0, 0.0, 3.0]  # ADE 0.75, FDE 3.0
    modes[0, 1, :, 0] = [1.5, 1.5, 1.5, 1.0]  # ADE 1.375, FDE 1.0
    modes[1, 0, :, 0] = [2.0, 2.0, 2.0, 2.0]  # FDE exactly 2: not a miss
    modes[1, 1, :, 0] = [3.0, 3.0, 3.0, 2.5]
    m = metrics.ForecastMetrics(rate_hz=1.0, fut_steps=4)
    m.update(pred=modes[:, 0], fut=fut, fut_valid=np.ones((2, 4), bool), modes=modes)
    r = m.result()
    assert r["minade_2"] == pytest.approx((0.75 + 2.0) / 2)
    assert r["minfde_2"] == pytest.approx((1.0 + 2.0) / 2)
    assert r["mr_2"] == 0.0
    m2 = metrics.ForecastMetrics(rate_hz=1.0, fut_steps=4)
    modes[1, :, 3, 0] += 0.01  # best FDE 2.01 > 2 m
    m2.update(pred=modes[:, 0], fut=fut, fut_valid=np.ones((2, 4), bool), modes=modes)
    assert m2.result()["mr_2"] == 0.5


def test_wsade_weights_and_groups():
    types = [AgentType.CAR, AgentType.UNKNOWN, AgentType.PEDESTRIAN, AgentType.BICYCLE,
             AgentType.MOTORCYCLE]
    err = np.array([1.0, 3.0, 5.0, 7.0, 9.0])
    fut = np.zeros((5, 2, 2))
    pred = np.zeros((5, 2, 2))
    pred[:, :, 1] = err[:, None]
    agent_type = np.zeros((5, 3), np.int8)  # (B, A): the target is agent 0
    agent_type[:, 0] = types
    agent_type[:, 1] = AgentType.PEDESTRIAN  # neighbours do not count
    m = metrics.ForecastMetrics(rate_hz=1.0, fut_steps=2)
    m.update(pred=pred, fut=fut, fut_valid=np.ones((5, 2), bool), agent_type=agent_type)
    r = m.result()
    assert (r["ade_vehicle"], r["ade_pedestrian"], r["ade_bike"]) == (2.0, 5.0, 8.0)
    assert (r["num_vehicle"], r["num_pedestrian"], r["num_bike"]) == (2, 1, 2)
    assert r["wsade"] == pytest.approx(0.20 * 2.0 + 0.58 * 5.0 + 0.22 * 8.0)
    assert r["wsfde"] == pytest.approx(r["wsade"])
    only_cars = metrics.ForecastMetrics(rate_hz=1.0, fut_steps=2)
    only_cars.update(pred=pred[:1], fut=fut[:1], fut_valid=np.ones((1, 2), bool),
                     agent_type=agent_type[:1, 0])
    assert only_cars.result()["wsade"] is None


def _random_batch(rng, b, t=25, k=3):
    fut = rng.normal(size=(b, t, 2)) * 5
    valid = rng.random((b, t)) > 0.2
    valid[rng.random(b) < 0.2] = False
    modes = fut[:, None] + rng.normal(size=(b, k, t, 2)) * 2
    types = rng.integers(0, 7, size=b).astype(np.int8)
    return modes[:, 0], fut, valid, types, modes


def test_streaming_equals_one_shot_and_merge_and_json():
    rng = np.random.default_rng(1)
    pred, fut, valid, types, modes = _random_batch(rng, 50)
    task = get_task("highway")
    one = metrics.ForecastMetrics(task)
    one.update(pred=pred, fut=fut, fut_valid=valid, agent_type=types, modes=modes)
    streamed = metrics.ForecastMetrics(task)
    shard = metrics.ForecastMetrics(task)
    for lo, hi in [(0, 7), (7, 30), (30, 50)]:
        target = streamed if lo < 30 else shard
        target.update(pred=pred[lo:hi], fut=fut[lo:hi], fut_valid=valid[lo:hi],
                      agent_type=types[lo:hi], modes=modes[lo:hi])
    streamed.merge(shard)
    a, b = one.result(), streamed.result()
    assert a.keys() == b.keys()
    for key in a:
        assert a[key] == pytest.approx(b[key], rel=1e-12), key
    assert json.loads(json.dumps(a)) == a


def test_format_table_rows_and_missing_values():
    hw = metrics.format_table({"model": {"rmse_1s": 0.5, "rmse_avg": 1.0},
                               "constant velocity": {}}, get_task("highway"))
    lines = hw.splitlines()
    assert len(lines) == 4 and "5 s" in lines[0] and "AVG" in lines[0]
    assert "0.50" in lines[2] and "-" in lines[3]
    urban = metrics.format_table({"m": {"wsade": 1.234}}, "urban")
    assert "WSADE" in urban and "1.23" in urban
