"""Issue 14 item 3: headings follow the motion, standing targets are "keep", and a
standing target's window frame is its last moving heading.

Fixtures (tests/heading_fixtures.py): ApolloScape files whose heading column is random
where agents are slow (and in 2/3 of the rows where they move), with standing agents
whose positions jitter by 3 cm; hand-made agents always, the SUMO crossing where SUMO is
installed.
"""

from __future__ import annotations

import numpy as np
import pytest

from cotdrive_jax.data import labels as L
from cotdrive_jax.data.readers import read_apolloscape, read_highd
from cotdrive_jax.data.tasks import LATERAL, get_task
from cotdrive_jax.data.tracks import (
    HEADING_AGREE_DEG,
    AgentType,
    derive_kinematics,
    motion_heading,
    track_key,
    wrap_angle,
)
from cotdrive_jax.data.windows import make_windows
from tests import fixtures as F
from tests import heading_fixtures as H
from tests.track_builders import straight_track, table_of

URBAN = get_task("urban")


def _deg(a):
    return np.rad2deg(np.abs(wrap_angle(np.asarray(a, np.float64))))


# ------------------------------------------------------------------- the heading rule


def _one_track(x, y, rate=10.0):
    n = len(x)
    return track_key(np.zeros(n), np.ones(n)), np.arange(n) / rate, np.asarray(x), \
        np.asarray(y)


def test_path_heading_column_only_where_it_agrees():
    # +y at 5 m/s, 10 Hz; the column is right on the first half, 90 deg off on the rest.
    n = 40
    keys, t, x, y = _one_track(np.zeros(n), 0.5 * np.arange(n))
    column = np.r_[np.full(20, np.pi / 2 + 0.05), np.full(20, 0.0)]
    h, moving = motion_heading(keys, t, x, y, column=column)
    assert moving.all()
    np.testing.assert_allclose(h[:20], np.pi / 2 + 0.05, atol=1e-6)  # agrees: column
    np.testing.assert_allclose(h[20:], np.pi / 2, atol=1e-6)  # does not: the path


def test_standing_keeps_last_moving_heading_first_before_moving():
    # 10 Hz: stand 2 s, drive +x 3 s, stand 3 s, drive +y 3 s; the column is garbage.
    x = np.r_[np.zeros(20), 0.5 * np.arange(1, 31), np.full(30, 15.0), np.full(30, 15.0)]
    y = np.r_[np.zeros(80), 0.5 * np.arange(1, 31)]
    keys, t, x, y = _one_track(x, y)
    column = np.random.default_rng(0).uniform(-np.pi, np.pi, len(x))
    h, moving = motion_heading(keys, t, x, y, column=column, agree_deg=0.0)
    assert not moving[:15].any() and not moving[56:75].any()
    np.testing.assert_allclose(h[:15], 0.0, atol=1e-6)  # first moving heading
    np.testing.assert_allclose(h[56:75], 0.0, atol=1e-6)  # last moving heading, +x
    np.testing.assert_allclose(h[-20:], np.pi / 2, atol=1e-6)


def test_never_moving_column_or_zero_and_crawler_along_its_path():
    n = 50
    keys, t, x, y = _one_track(np.zeros(n), np.zeros(n))
    h, moving = motion_heading(keys, t, x, y, column=np.full(n, 0.7))
    assert not moving.any()
    np.testing.assert_allclose(h, 0.7, atol=1e-6)
    h, _ = motion_heading(keys, t, x, y)
    np.testing.assert_allclose(h, 0.0)
    # 0.2 m/s towards -y: never 0.5 m within 1 s, 1 m over the track.
    keys, t, x, y = _one_track(np.zeros(n), -0.02 * np.arange(n))
    h, moving = motion_heading(keys, t, x, y, column=np.full(n, 0.7))
    assert moving.all()
    np.testing.assert_allclose(h, -np.pi / 2, atol=1e-6)


def test_ten_hertz_jitter_does_not_turn_a_standing_agent():
    # 3 cm of jitter at 10 Hz: central-difference speeds ~0.2-0.4 m/s (the old rule
    # counted 0.2 m/s as moving); displacement over 1 s stays far below 0.5 m.
    rng = np.random.default_rng(1)
    drive = 0.8 * np.arange(30)  # 8 m/s along +x for 3 s
    x = np.r_[drive, np.full(100, drive[-1])]
    y = np.zeros(len(x))
    x[30:] += 0.03 * rng.standard_normal(100)
    y[30:] += 0.03 * rng.standard_normal(100)
    n = len(x)
    kin = derive_kinematics(np.zeros(n), np.ones(n), np.arange(n) / 10.0, x, y)
    assert np.median(kin["speed"][35:]) > 0.2  # what fooled the speed threshold
    assert _deg(kin["heading"][30:]).max() < 5.0


def test_highd_standing_vehicle_keeps_forward_heading(tmp_path):
    # Direction 1 is mirrored: v = 0 gave atan2(0, -0) = pi (backwards) before.
    v = F.highd_vehicle(1, 1, [2], n=100, x0=380.0)
    v["xc"][50:] = v["xc"][49]
    v["vx"][50:] = 0.0
    t = read_highd(F.write_highd(tmp_path, vehicles=[v, *F.default_highd_vehicles()[1:]]))
    h = t["heading"][t["agent"] == 1]
    assert _deg(h).max() < 1e-3


# ----------------------------------------------------------------- standing targets


def test_keep_if_standing_is_pure():
    lat = np.array([L.LEFT, L.RIGHT, L.LEFT, L.KEEP], np.int8)
    dx = np.array([[0.1, -0.2], [0.0, 3.0], [0.5, 0.8], [0.0, 0.0]])
    dy = np.array([[0.1, 0.3], [0.0, 0.0], [0.5, 0.8], [5.0, 0.0]])
    valid = np.array([[True, True], [True, False], [True, True], [True, True]])
    ext = L.path_extent(dx, dy, valid)
    np.testing.assert_allclose(ext, [np.hypot(0.2, 0.3), 0.0, np.hypot(0.8, 0.8), 5.0])
    out = L.keep_if_standing(lat, path_m=ext, min_path_m=1.0)
    assert out.tolist() == [L.KEEP, L.KEEP, L.LEFT, L.KEEP]


def test_highway_standing_target_with_flickering_lane_is_keep():
    # A car standing in a jam whose lane id flickers 2 <-> 3 (and 10 cm of lateral noise)
    # beside a car changing lanes for real.
    hw = get_task("highway")
    rng = np.random.default_rng(0)
    stand = straight_track(1, n=200, speed=0.0, x0=50.0, lane=2)
    stand["lane"] = np.where(np.arange(200) // 15 % 2 == 0, 2, 3)
    stand["y"] = stand["y"] + 0.1 * rng.standard_normal(200)
    stand["heading"][:] = 0.0
    moving = [straight_track(a, n=200, speed=20.0, x0=-40.0 * a, lane=1) for a in (2, 3, 4)]
    moving[0]["lane"][100:] = 2  # a real lane change to the right at frame 100
    w = make_windows(table_of([stand, *moving]), hw, seed=0)
    lat = w["lat"][w["agent_id"] == 1]
    assert len(lat) and (lat == L.KEEP).all()
    changer = w["lat"][(w["agent_id"] == 2) & (np.abs(w["frame"] - 100) <= 10)]
    assert (changer == LATERAL.index("right")).all()
    # Without the rule the flicker would be a lane change (the task's min_path_m = 0).
    w0 = make_windows(table_of([stand, *moving]), hw.replace(min_path_m=0.0), seed=0)
    assert (w0["lat"][w0["agent_id"] == 1] != L.KEEP).any()


# ---------------------------------------------------------------- the fault, end to end


def _check(w, truth, *, frames_per_step=1, agree_at=0.97, frame_tol_deg=20.0,
           frame_p50_deg=3.0, column=True):
    ext = H.path_extent(w)
    standing = ext < URBAN.min_path_m
    assert standing.sum() > 500 and (~standing).sum() > 300
    # (a) standing targets are all "keep".
    assert (w["lat"][standing] == L.KEEP).all()
    # (b) moving targets' labels agree with the true heading change. A vehicle's
    # disagreements lie near the 30 deg threshold: within 2 x 15 deg, what a column
    # agreeing with the path (HEADING_AGREE_DEG) may shift the two headings compared.
    # (Pedestrians also disagree where SUMO's angle is not their path, at walking areas,
    # or where they turn on the spot at t0.)
    vehicle = np.isin(w["agent_type"][:, 0], [int(AgentType.CAR), int(AgentType.TRUCK),
                                              int(AgentType.BUS)])
    true = H.true_labels(w, truth, frames_per_step)
    agree = true == w["lat"]
    assert agree[~standing].mean() >= agree_at, agree[~standing].mean()
    fv = w["fut_valid"]
    last = fv.shape[1] - 1 - np.argmax(fv[:, ::-1], -1)
    change = wrap_angle(
        truth.at(w["agent_id"], w["frame"] + (last + 1) * frames_per_step, "heading")
        - truth.at(w["agent_id"], w["frame"], "heading"))
    off = np.abs(np.rad2deg(np.abs(change)) - H.TURN_DEG)
    assert (off[~standing & vehicle & ~agree] < 2 * HEADING_AGREE_DEG).all()
    # (c) the history of a moving target lies behind it (+y forward): every vehicle; a
    # pedestrian turning sharply at t0 (SUMO walking areas) may have it to the side.
    moved = H.path_extent(w, future=False) >= URBAN.min_path_m
    behind = H.mean_hist_y(w) < 0
    assert behind[moved & vehicle].all()
    assert behind[moved].mean() > 0.998
    # (d) a standing target's frame is its last moving heading (its first before it
    # has moved; the column where it never moves).
    last_moving = truth.at(w["agent_id"], w["frame"], "last_moving")
    has_moved = standing & np.isfinite(last_moving)
    err = _deg(w["theta"][has_moved] - last_moving[has_moved])
    assert has_moved.sum() > 200
    assert np.median(err) < frame_p50_deg and (err < frame_tol_deg).mean() > 0.99, (
        np.median(err), (err < frame_tol_deg).mean())
    never = standing & ~np.isfinite(last_moving)
    col = truth.at(w["agent_id"][never], w["frame"][never], "column")
    assert never.any() and _deg(w["theta"][never] - (col if column else 0.0)).max() < 1e-3
    return H.window_metrics(w, truth, frames_per_step=frames_per_step)


def test_faulty_column_and_jitter_hand_made_agents(tmp_path):
    truth = H.faulty_apollo(tmp_path / "f.txt", sumo=False)
    w = make_windows(read_apolloscape(tmp_path / "f.txt"), URBAN, seed=0)
    m = _check(w, truth)
    assert m["standing_turn"] == 0.0 and m["moving_hist_not_behind"] == 0.0


def test_faulty_column_and_jitter_at_ten_hertz(tmp_path):
    # 10 Hz rows (the 2 Hz task keeps every 5th): jitter speeds now reach ~0.3 m/s.
    # With the column ("auto"), a random column within 15 deg of the path at an
    # agent's last moving row is what it keeps: a few of the 16 agents that stop do.
    truth = H.faulty_apollo(tmp_path / "f.txt", sumo=False, rate=10.0)
    for mode, p50 in (("auto", 8.0), ("derived", 3.0)):
        table = read_apolloscape(tmp_path / "f.txt", frame_rate=10.0, heading=mode)
        _check(make_windows(table, URBAN, seed=0), truth, frames_per_step=5,
               frame_p50_deg=p50, column=mode == "auto")


@pytest.mark.sumo
@pytest.mark.slow
def test_faulty_column_and_jitter_sumo_crossing(tmp_path):
    truth = H.faulty_apollo(tmp_path / "f.txt", sumo=True, minutes=2.0, seed=3)
    w = make_windows(read_apolloscape(tmp_path / "f.txt"), URBAN, seed=0)
    m = _check(w, truth)
    assert m["standing_turn"] == 0.0 and m["moving_label_agree"] > 0.98
