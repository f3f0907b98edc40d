"""Windows: vectorised gather vs a per-window reference, frames, neighbours, labels."""

from __future__ import annotations

import numpy as np
import pytest

from cotdrive_jax.data import labels
from cotdrive_jax.data.resample import resample
from cotdrive_jax.data.splits import assign_splits, plan_splits
from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL, get_task, window_schema
from cotdrive_jax.data.windows import make_windows, split_windows
from tests.track_builders import random_highway, straight_track, table_of

HIGHWAY = get_task("highway")


def _reference_windows(table, task):
    """Slow per-window reimplementation of the window rules, for comparison."""
    rows = resample(table, task.rate_hz)
    by = {}
    for i in range(len(rows)):
        key = (int(rows["recording"][i]), int(rows["agent"][i]))
        by.setdefault(key, {})[int(rows["step"][i])] = i
    out = []
    for (rec, agent), steps in by.items():
        for s, i in steps.items():
            if s % task.stride:
                continue
            if not all(s - k in steps for k in range(task.required_hist)):
                continue
            if not all(s + k in steps for k in range(1, task.min_fut_steps + 1)):
                continue
            # Neighbours: same recording, direction and step, nearest first.
            cands = []
            for (rec2, agent2), steps2 in by.items():
                if rec2 != rec or agent2 == agent or s not in steps2:
                    continue
                j = steps2[s]
                if rows["direction"][j] != rows["direction"][i]:
                    continue
                d = np.hypot(rows["x"][j] - rows["x"][i], rows["y"][j] - rows["y"][i])
                if d <= task.neighbour_radius_m:
                    cands.append((d, agent2))
            cands.sort()
            nbs = [a for _, a in cands[:task.max_neighbours]]
            # Histories of the target and each neighbour, relative to the target at t0.
            hist = np.zeros((1 + task.max_neighbours, task.hist_steps, 2))
            hv = np.zeros((1 + task.max_neighbours, task.hist_steps), bool)
            for a, who in enumerate([agent] + nbs):
                steps_a = by[(rec, who)]
                for k in range(task.hist_steps):
                    st = s - (task.hist_steps - 1) + k
                    if st in steps_a:
                        j = steps_a[st]
                        hist[a, k] = [-(rows["y"][j] - rows["y"][i]),
                                      rows["x"][j] - rows["x"][i]]
                        hv[a, k] = True
            fut = np.zeros((task.fut_steps, 2))
            fv = np.zeros(task.fut_steps, bool)
            for k in range(task.fut_steps):
                if s + k + 1 in steps:
                    j = steps[s + k + 1]
                    fut[k] = [-(rows["y"][j] - rows["y"][i]), rows["x"][j] - rows["x"][i]]
                    fv[k] = True
            out.append(dict(key=(rec, agent, int(rows["frame"][i])), nbs=nbs, hist=hist, hv=hv,
                            fut=fut, fv=fv))
    return out


def test_vectorised_windows_match_reference():
    table = random_highway(seed=3, n_agents=40, n_frames=300)
    task = HIGHWAY.replace(max_neighbours=4)
    w = make_windows(table, task, seed=0)
    ref = _reference_windows(table, task)
    assert len(ref) == len(w["lat"]) > 100
    index = {(int(r), int(a), int(f)): n for n, (r, a, f) in
             enumerate(zip(w["recording"], w["agent_id"], w["frame"], strict=True))}
    for r in ref:
        n = index[r["key"]]
        assert list(w["neighbour_id"][n][w["neighbour_id"][n] >= 0]) == r["nbs"]
        np.testing.assert_array_equal(w["hist_valid"][n], r["hv"])
        np.testing.assert_allclose(w["hist"][n, :, :, :2], r["hist"], atol=2e-3)
        np.testing.assert_array_equal(w["fut_valid"][n], r["fv"])
        np.testing.assert_allclose(w["fut"][n], r["fut"] * r["fv"][:, None], atol=2e-3)


def test_schema_shapes_and_dtypes():
    table = random_highway(seed=1, n_agents=20, n_frames=200)
    w = make_windows(table, HIGHWAY, seed=0)
    for name, (shape, dtype) in window_schema(HIGHWAY).items():
        assert w[name].shape[1:] == shape, name
        assert w[name].dtype == dtype, name
    # Masked entries are zero, never stale data from another track.
    assert np.all(w["hist"][~w["hist_valid"]] == 0)
    assert np.all(w["fut"][~w["fut_valid"]] == 0)
    assert np.all(w["hist_valid"][~w["agent_valid"]] == 0)
    # Target at the origin at t0, always present.
    assert w["agent_valid"][:, 0].all()
    np.testing.assert_allclose(w["hist"][:, 0, -1, :2], 0.0, atol=1e-4)


def test_target_frame_highway_forward_is_plus_y_and_right_is_plus_x():
    # Target drives +x at 20 m/s; a neighbour 3.5 m to its right (world -y), 10 m ahead.
    tr = [straight_track(1, n=120, speed=20.0, y0=0.0),
          straight_track(2, n=120, speed=20.0, x0=10.0, y0=-3.5)]
    w = make_windows(table_of(tr), HIGHWAY, seed=0)
    n = np.flatnonzero(w["agent_id"] == 1)[0]
    # 5 Hz: one step = 0.2 s = 4 m forward.
    np.testing.assert_allclose(w["fut"][n, 0], [0.0, 4.0], atol=1e-4)
    np.testing.assert_allclose(w["hist"][n, 0, -2, :2], [0.0, -4.0], atol=1e-4)
    np.testing.assert_allclose(w["hist"][n, 1, -1, :2], [3.5, 10.0], atol=1e-4)
    assert w["neighbour_id"][n, 0] == 2 and w["agent_valid"][n, 1]
    assert not w["agent_valid"][n, 2:].any()


def test_target_frame_urban_rotates_to_heading():
    urban = get_task("urban")
    north = np.pi / 2
    tr = [straight_track(1, n=40, rate=2.0, speed=5.0, heading=north, lane=-1, lane_sign=0)]
    w = make_windows(table_of(tr, rate=2.0), urban, seed=0)
    assert len(w["lat"]) > 0
    np.testing.assert_allclose(w["fut"][0, :3], [[0, 2.5], [0, 5.0], [0, 7.5]], atol=1e-4)
    np.testing.assert_allclose(w["hist"][0, 0, :, 2], 0.0, atol=1e-5)  # relative heading
    np.testing.assert_allclose(w["theta"], north, atol=1e-6)
    assert not w["lane_known"].any()


def test_urban_turn_labels_follow_heading_change():
    urban = get_task("urban")
    rate, n = 2.0, 30
    t = np.arange(n) / rate
    # Drive +x, then turn left by 90 degrees over 3 s starting at t=6 s.
    heading = np.clip((t - 6.0) / 3.0, 0, 1) * (np.pi / 2)
    v = 6.0
    x = np.cumsum(v * np.cos(heading)) / rate
    y = np.cumsum(v * np.sin(heading)) / rate
    tr = {"recording": np.zeros(n), "agent": np.ones(n), "frame": np.arange(n), "x": x,
          "y": y}
    table = table_of([tr], rate=2.0)
    for sign, expect in ((1, "left"), (-1, "right")):
        mirrored = table.take(np.arange(len(table)))
        mirrored.columns["y"] = sign * table["y"]
        mirrored.columns["heading"] = sign * table["heading"]
        w = make_windows(mirrored, urban, seed=0)
        at = np.flatnonzero(np.isclose(w["t0"], 5.5))[0]  # turn fully inside the future
        assert LATERAL[w["lat"][at]] == expect
        # Geometry agrees with the label: a left turn ends left (-x) of the start.
        assert np.sign(w["fut"][at, -1, 0]) == (-1 if expect == "left" else 1)
        assert LATERAL[w["lat"][0]] == "keep"  # t0 = 2.5 s, turn beyond the future


@pytest.mark.parametrize("source,lane_sign,lane_from,lane_to,expect", [
    ("ngsim: ids grow to the right", 1, 2, 3, "right"),
    ("highD drivingDirection 2: ids grow to the right", 1, 5, 6, "right"),
    ("highD drivingDirection 1: ids grow to the left", -1, 2, 3, "left"),
    ("SUMO lane index: 0 is rightmost", -1, 0, 1, "left"),
    ("SUMO lane index, back to the right", -1, 1, 0, "right"),
])
def test_lane_change_labels_per_source(source, lane_sign, lane_from, lane_to, expect):
    # 30 s track at 10 Hz, lane change at 15 s.
    tr = straight_track(1, n=300, lane=lane_from, lane_sign=lane_sign, lane_change_at=150,
                        lane_to=lane_to)
    w = make_windows(table_of([tr]), HIGHWAY, seed=0)
    t0 = w["t0"]
    lat = np.array(LATERAL)[w["lat"]]
    # CS-LSTM: within 4 s before or after the change the window is the maneuver.
    near = np.abs(t0 - 15.0) < 3.9
    far = np.abs(t0 - 15.0) > 4.1
    assert (lat[near] == expect).all(), source
    assert (lat[far] == "keep").all(), source


def test_lateral_without_lanes_uses_displacement():
    n = 300
    tr = straight_track(1, n=n, lane=-1, lane_sign=0)
    tr["y"] = np.where(np.arange(n) < 150, 0.0, 3.5)  # jump one lane to the left
    with pytest.raises(ValueError, match="no lane ids .*lanes_required=False"):
        make_windows(table_of([tr]), HIGHWAY, seed=0)
    w = make_windows(table_of([tr]), HIGHWAY.replace(lanes_required=False), seed=0)
    lat = np.array(LATERAL)[w["lat"]]
    assert (lat[np.abs(w["t0"] - 15.0) < 3.9] == "left").all()
    assert (lat[np.abs(w["t0"] - 15.0) > 4.1] == "keep").all()
    assert not w["lane_known"].any()
    assert np.all(w["hist"][..., 5] == 0)


@pytest.mark.parametrize("accel,expect", [(-2.5, "decelerate"), (0.0, "keep"),
                                          (2.5, "accelerate")])
def test_braking_and_acceleration_labels(accel, expect):
    # 20 m/s for 10 s, then constant acceleration from t = 10 s for 5 s, then hold.
    rate, n = 10.0, 300
    t = np.arange(n) / rate
    v = 20.0 + accel * np.clip(t - 10.0, 0.0, 5.0)
    x = np.concatenate([[0.0], np.cumsum(v[:-1]) / rate])
    tr = {"recording": np.zeros(n), "agent": np.ones(n), "frame": np.arange(n), "x": x,
          "y": np.zeros(n), "speed": v, "lane": np.ones(n), "lane_sign": np.ones(n)}
    w = make_windows(table_of([tr]), HIGHWAY, seed=0)
    at = np.flatnonzero(np.isclose(w["t0"], 10.0))[0]
    # Ratio = mean future speed over 5 s / mean history speed over 3 s.
    assert LONGITUDINAL[w["lon"][at]] == expect
    early = np.flatnonzero(np.isclose(w["t0"], 3.0))[0]
    assert LONGITUDINAL[w["lon"][early]] == "keep"


def test_speed_ratio_thresholds_exactly():
    hv = np.ones((4, 3), bool)
    fv = np.ones((4, 2), bool)
    hist = np.full((4, 3), 10.0)
    fut = np.array([[7.9] * 2, [8.1] * 2, [12.4] * 2, [12.6] * 2])
    got = labels.longitudinal(hist_speed=hist, hist_valid=hv, fut_speed=fut, fut_valid=fv,
                              decel_ratio=0.8, accel_ratio=1.25, min_speed_mps=0.5)
    assert list(got) == [labels.DECELERATE, labels.LON_KEEP, labels.LON_KEEP,
                         labels.ACCELERATE]
    # Masked steps do not count: a huge masked speed changes nothing.
    fut2 = fut.copy()
    fut2[:, 1] = 1000.0
    fv2 = fv.copy()
    fv2[:, 1] = False
    got2 = labels.longitudinal(hist_speed=hist, hist_valid=hv, fut_speed=fut2,
                               fut_valid=fv2, decel_ratio=0.8, accel_ratio=1.25,
                               min_speed_mps=0.5)
    assert list(got2) == list(got)
    assert list(labels.collapse_longitudinal(got, 2)) == [1, 0, 0, 0]


def test_neighbours_exclude_other_direction_and_far_agents():
    tr = [straight_track(1, n=120), straight_track(2, n=120, x0=5.0, direction=1),
          straight_track(3, n=120, x0=200.0), straight_track(4, n=120, x0=-20.0),
          straight_track(5, n=120, x0=8.0, y0=3.5)]
    w = make_windows(table_of(tr), HIGHWAY, seed=0)
    n = np.flatnonzero(w["agent_id"] == 1)[0]
    assert list(w["neighbour_id"][n][:3]) == [5, 4, -1]


def test_gaps_are_masked_not_bridged():
    tr = straight_track(1, n=200)
    keep = np.ones(200, bool)
    keep[100:104] = False  # 0.4 s gap -> grid steps 50, 51 missing at 5 Hz
    tr = {k: v[keep] for k, v in tr.items()}
    w = make_windows(table_of([tr]), HIGHWAY, seed=0)
    # No window has its centre where the full history would cross the gap.
    steps = np.round(w["t0"] * 5).astype(int)
    assert not np.any((steps >= 52) & (steps < 52 + 15))
    # Windows before the gap see it as masked future steps.
    n = np.flatnonzero(steps == 45)[0]
    assert list(np.flatnonzero(~w["fut_valid"][n])) == [4, 5]


def test_stride_and_min_future():
    tr = straight_track(1, n=200)
    w1 = make_windows(table_of([tr]), HIGHWAY, seed=0)
    w2 = make_windows(table_of([tr]), HIGHWAY.replace(stride=5), seed=0)
    w3 = make_windows(table_of([tr]), HIGHWAY.replace(min_fut_steps=25), seed=0)
    assert len(w1["lat"]) == 100 - 15 - 1  # 100 grid steps, 15 before, 1 after
    assert len(w2["lat"]) == len(np.arange(15, 99)[np.arange(15, 99) % 5 == 0])
    assert len(w3["lat"]) == 100 - 15 - 25
    assert w3["fut_valid"].all()


def test_splits_disjoint_by_vehicle_and_seeded():
    table = random_highway(seed=5, n_agents=60, recordings=2)
    w = make_windows(table, HIGHWAY, seed=7, split_by="agent")
    parts = split_windows(w)
    ids = {name: set(zip(p["recording"], p["agent_id"], strict=True))
           for name, p in parts.items()}
    assert not ids["train"] & ids["val"]
    assert not ids["train"] & ids["test"]
    assert not ids["val"] & ids["test"]
    again = make_windows(table, HIGHWAY, seed=7, split_by="agent")
    np.testing.assert_array_equal(w["split"], again["split"])
    other = make_windows(table, HIGHWAY, seed=8, split_by="agent")
    assert not np.array_equal(w["split"], other["split"])


def test_split_fractions_per_recording():
    rec = np.repeat([0, 1], 500)
    agent = np.tile(np.arange(500), 2)
    s = assign_splits(rec, agent, seed=0)
    for r in (0, 1):
        counts = np.bincount(s[rec == r], minlength=3)
        assert list(counts) == [350, 50, 100]
    with pytest.raises(ValueError, match="fractions"):
        assign_splits(rec, agent, seed=0, fractions=(0.5, 0.5, 0.5))


def test_resample_integer_and_fractional_rates():
    tr = straight_track(1, n=101, rate=25.0, speed=10.0)
    rows = resample(table_of([tr], rate=25.0), 5.0)
    np.testing.assert_array_equal(rows["frame"], np.arange(0, 101, 5))
    # 3 Hz -> 2 Hz needs interpolation; linear motion is reproduced exactly.
    tr = straight_track(1, n=31, rate=3.0, speed=6.0)
    rows = resample(table_of([tr], rate=3.0), 2.0)
    np.testing.assert_allclose(rows["t"], np.arange(0, 10.01, 0.5))
    np.testing.assert_allclose(rows["x"], 6.0 * rows["t"], atol=1e-9)
    # A gap longer than 1.5 source periods is not interpolated across.
    keep = np.ones(31, bool)
    keep[10:14] = False
    tr = {k: v[keep] for k, v in straight_track(1, n=31, rate=3.0).items()}
    rows = resample(table_of([tr], rate=3.0), 2.0)
    assert not np.any((rows["t"] > 3.0 + 1e-9) & (rows["t"] < 14 / 3 - 1e-9))


def test_empty_table_gives_empty_windows():
    tr = straight_track(1, n=10)  # 2 s: shorter than 3 s history
    w = make_windows(table_of([tr]), HIGHWAY, seed=0)
    assert len(w["lat"]) == 0 and w["hist"].shape[1:] == window_schema(HIGHWAY)["hist"][0]


def test_unknown_lanes_at_the_span_ends_say_nothing():
    # As a CS-LSTM .mat import: lanes unknown in the first 3 s and the last frames.
    tr = straight_track(1, n=300, lane=2, lane_sign=1)
    tr["lane"][:30] = -1
    tr["lane"][-5:] = -1
    tr["lane_sign"][:30] = 0
    tr["lane_sign"][-5:] = 0
    w = make_windows(table_of([tr]), HIGHWAY, seed=0)
    assert (w["lat"] == labels.KEEP).all()
    # A real change still shows.
    tr["lane"][150:-5] = 3
    w = make_windows(table_of([tr]), HIGHWAY, seed=0)
    lat = np.array(LATERAL)[w["lat"]]
    assert (lat[np.abs(w["t0"] - 15.0) < 3.9] == "right").all()
    assert (lat[np.abs(w["t0"] - 15.0) > 4.1] == "keep").all()


def test_lane_change_span_counts_time_not_rows_across_gaps():
    # A 6 s hole (20.0-25.9 s), then a lane change at 27 s.
    tr = straight_track(1, n=400, lane=2, lane_sign=1, lane_change_at=270, lane_to=3)
    keep = np.ones(400, bool)
    keep[200:260] = False
    tr = {k: v[keep] for k, v in tr.items()}
    w = make_windows(table_of([tr]), HIGHWAY, seed=0, split_by="agent")  # keeps them all
    lat = np.array(LATERAL)[w["lat"]]
    before = w["t0"] < 20.0
    # 20 rows after t0 = 19 s lie past the hole (29 s, after the change), but 4 s after
    # it is 23 s, still in lane 2: by time, every window before the hole is "keep".
    assert before.sum() > 10 and (lat[before] == "keep").all()
    after = (w["t0"] >= 29.0) & (w["t0"] < 30.9)  # within 4 s after the change
    assert after.sum() > 5 and (lat[after] == "right").all()


def test_published_split_is_kept():
    tracks = [straight_track(a, n=120, x0=10.0 * a) for a in range(1, 7)]
    for a, tr in enumerate(tracks):
        tr["split"] = np.full(len(tr["x"]), a % 3)
    w = make_windows(table_of(tracks), HIGHWAY, seed=0)
    np.testing.assert_array_equal(w["split"], (w["agent_id"] - 1) % 3)
    assert plan_splits(table_of(tracks), seed=0, span_s=8.0).rule == "published"
    del tracks[0]["split"]
    for tr in tracks[1:]:
        del tr["split"]
    assert plan_splits(table_of(tracks), seed=0, span_s=8.0).rule == "time"


def test_upsampling_is_refused_unless_asked():
    tr = straight_track(1, n=60, rate=2.0, lane=-1, lane_sign=0)
    with pytest.raises(ValueError, match="2 Hz, below the task rate 5 Hz"):
        make_windows(table_of([tr], rate=2.0), HIGHWAY, seed=0)
    rows = resample(table_of([tr], rate=2.0), 5.0, allow_upsample=True)
    assert len(rows) == 148


def test_lane_valid_masks_unknown_neighbour_lanes():
    tr = [straight_track(1, n=120, lane=2), straight_track(2, n=120, x0=10.0, lane=3),
          straight_track(3, n=120, x0=20.0, lane=-1, lane_sign=0)]
    w = make_windows(table_of(tr), HIGHWAY, seed=0)
    n = np.flatnonzero(w["agent_id"] == 1)[0]
    assert list(w["neighbour_id"][n][:2]) == [2, 3]
    assert w["lane_valid"][n, :2].all() and not w["lane_valid"][n, 2].any()
    np.testing.assert_array_equal(w["hist"][n, 1, :, 5], 1.0)  # one lane to the right
    np.testing.assert_array_equal(w["hist"][n, 2, :, 5], 0.0)
    assert w["hist_valid"][n, 2].all()


def test_lane_change_before_an_unknown_end_row_still_counts():
    # Lane 2 -> 3 at 15 s; the track's last 2 s have no lane (a CS-LSTM import's tail).
    tr = straight_track(1, n=190, lane=2, lane_sign=1, lane_change_at=150, lane_to=3)
    tr["lane"][-20:] = -1
    tr["lane_sign"][-20:] = 0
    w = make_windows(table_of([tr]), HIGHWAY, seed=0)
    lat = np.array(LATERAL)[w["lat"]]
    # t0 = 12 s looks 4 s ahead to 16 s, clamped to the track end (18.9 s, lane unknown):
    # the change at 15 s lies inside the span and must be seen.
    near = (w["t0"] > 11.2) & (w["t0"] < 15.0)
    assert near.sum() > 10 and (lat[near] == "right").all()
    assert (lat[w["t0"] < 10.9] == "keep").all()


def test_published_lateral_labels_win():
    tr = straight_track(1, n=120, lane=2, lane_sign=1)
    tr["lat_label"] = np.where(np.arange(120) % 2 == 0, 1, -1)  # "left" on even frames
    w = make_windows(table_of([tr]), HIGHWAY, seed=0)
    even = w["frame"] % 2 == 0
    assert even.all()  # 5 Hz from 10 Hz keeps the even frames
    assert (w["lat"] == 1).all()


def test_highway_task_refuses_tracks_not_travelling_plus_x():
    tr = straight_track(1, n=120, heading=np.pi)  # drives -x (a map frame)
    with pytest.raises(ValueError, match="does not travel along \\+x"):
        make_windows(table_of([tr]), HIGHWAY, seed=0)
    make_windows(table_of([tr]), get_task("urban"), seed=0)  # urban rotates: fine


def test_splits_are_stable_when_one_vehicle_is_dropped():
    rec = np.zeros(400, np.int64)
    agent = np.arange(400)
    s = assign_splits(rec, agent, seed=3)
    keep = agent != 123
    s2 = assign_splits(rec[keep], agent[keep], seed=3)
    moved = int((s[keep] != s2).sum())
    assert moved <= 2, moved  # only ids at the two cuts can move
    # The order is the seeded hash's, not the ids' (no "low ids are train").
    assert 0.2 < s[:100].astype(bool).mean() < 0.4
