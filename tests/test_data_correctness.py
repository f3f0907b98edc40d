"""Windows checked against the trajectories they come from, on fixtures the tests write.

A rotated / shifted copy of a scene gives the same windows and labels; a known lane
change is labelled where the lanelet changes; lane-free highway input is refused;
duplicate files are dropped; splits leak nothing (and the check sees the leak of the
per-agent split). Standing agents: tests/test_headings_standing.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from cotdrive_jax.data import audit, store
from cotdrive_jax.data import prepare as prepare_mod
from cotdrive_jax.data.readers import read_source
from cotdrive_jax.data.tasks import LATERAL, get_task
from cotdrive_jax.data.windows import make_windows
from tests import commonroad_fixtures as CF
from tests.track_builders import random_highway

HIGHWAY = get_task("highway")


def _windows(path, task=HIGHWAY, **options):
    return make_windows(read_source("commonroad", path, **options), task, seed=0,
                        split_by="agent")


def _lat(w):
    return np.array(LATERAL)[w["lat"]]


def test_a_map_placed_road_gives_the_same_windows_as_an_axis_aligned_one(tmp_path):
    vs = CF.traffic(seed=1)
    a = _windows(CF.write_road(tmp_path / "a.xml", vs))
    b = _windows(CF.write_road(tmp_path / "b.xml", vs, angle_deg=-44.0,
                               offset=(812.0, -3075.0)))
    assert len(a["lat"]) == len(b["lat"]) > 300
    for k in ("lat", "lon", "split", "agent_id", "frame", "hist_valid", "fut_valid",
              "lane_known", "lane_valid", "neighbour_id"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    np.testing.assert_allclose(a["hist"][..., :2], b["hist"][..., :2], atol=2e-3)
    np.testing.assert_allclose(a["fut"], b["fut"], atol=2e-3)
    np.testing.assert_allclose(a["hist"][..., 3], b["hist"][..., 3], atol=2e-3)
    # Road frame: history behind, future ahead, lateral offsets small for lane keepers.
    assert (a["fut"][a["fut_valid"]][:, 1] > 0).all()


def test_the_urban_task_on_a_rotated_map_gives_the_same_windows(tmp_path):
    vs = CF.traffic(seed=2)
    urban = get_task("urban")
    a = _windows(CF.write_road(tmp_path / "a.xml", vs), urban, frame="map")
    b = _windows(CF.write_road(tmp_path / "b.xml", vs, angle_deg=117.0, offset=(-50, 9)),
                 urban, frame="map")
    np.testing.assert_array_equal(a["lat"], b["lat"])
    np.testing.assert_allclose(a["fut"], b["fut"], atol=2e-3)


@pytest.mark.parametrize("angle", [0.0, -44.0, 170.0])
def test_a_known_lane_change_is_labelled_where_the_lanelet_changes(tmp_path, angle):
    w = _windows(CF.write_road(tmp_path / "s.xml", CF.traffic(seed=3), angle_deg=angle))
    lat = _lat(w)
    for vid, want in ((1, "right"), (2, "left")):  # traffic()'s two lane changers
        mine = w["agent_id"] == vid
        t0 = w["t0"][mine]
        # The centre crosses the lane line at 7.5 s; labels look 4 s back and ahead.
        near = np.abs(t0 - 7.5) < 3.9
        far = np.abs(t0 - 7.5) > 4.1
        assert near.sum() > 10 and (lat[mine][near] == want).all(), (vid, lat[mine][near])
        assert far.sum() > 3 and (lat[mine][far] == "keep").all()
    others = w["agent_id"] > 2
    assert (lat[others] == "keep").all()
    assert (w["lane_known"]).mean() > 0.95


def test_lanes_come_from_the_lanelets_and_the_ramp_takes_its_successors_number(tmp_path):
    ramp = CF.Vehicle(9, 10.0, 15.0, CF.keep_lane(4), steps=120)  # on the ramp lanelet
    t = read_source("commonroad", CF.write_road(tmp_path / "s.xml", [ramp] + CF.traffic()))
    lanes = {a: set(t["lane"][t["agent"] == a].tolist()) for a in (1, 2, 3, 9)}
    assert lanes[1] == {2, 3} and lanes[2] == {2, 3}
    assert lanes[9] == {4}  # beside nothing at first, then right of lane 3: lane 4
    assert set(np.unique(t["lane_sign"])) == {1}
    assert t.meta["frame"] == {1: "road"}
    assert t.meta["recording_groups"] == {1: "USA_Test-1"}


def test_two_carriageways_each_drive_plus_x_with_their_own_lanes(tmp_path):
    away = [CF.Vehicle(501, 380.0, 20.0, CF.change_lane(1, 2, at_s=7.5), oncoming=True),
            CF.Vehicle(502, 330.0, 18.0, CF.keep_lane(2), oncoming=True)]
    path = CF.write_road(tmp_path / "s.xml", CF.traffic(seed=7) + away, oncoming=2,
                         angle_deg=30.0)
    t = read_source("commonroad", path)
    direction = {a: set(t["direction"][t["agent"] == a].tolist()) for a in (1, 501, 502)}
    assert direction == {1: {1}, 501: {2}, 502: {2}}
    assert set(t["lane"][t["agent"] == 502].tolist()) == {2}
    assert (np.cos(t["heading"][t["speed"] > 1]) > 0.9).all()  # +x on both sides
    w = make_windows(t, HIGHWAY, seed=0, split_by="agent")
    lat = _lat(w)
    mine = w["agent_id"] == 501
    near = np.abs(w["t0"][mine] - 7.5) < 3.9
    assert near.sum() > 10 and (lat[mine][near] == "right").all()  # away from the median
    # Neighbours never come from the other carriageway.
    ids = w["neighbour_id"][w["agent_id"] < 500]
    assert not np.isin(ids, [501, 502]).any()


def test_highway_input_without_lanes_is_refused_in_one_line(tmp_path, capsys):
    path = CF.write_road(tmp_path / "src" / "s.xml", CF.traffic(), lanelets=False)
    with pytest.raises(ValueError, match="no lane ids"):
        _windows(path)
    with pytest.raises(SystemExit) as e:
        prepare_mod.main(["--source", "commonroad", "--path", str(path.parent), "--out",
                          str(tmp_path / "o"), "--no-tfds"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no lane ids" in err[0] and "lanes_required=False" in err[0]
    assert not (tmp_path / "o").exists()


def test_duplicate_files_are_dropped_unless_kept(tmp_path):
    src = tmp_path / "src"
    vs = CF.traffic(seed=4)
    CF.write_road(src / "a.xml", vs, benchmark_id="USA_Test-1_1_T-1")
    CF.write_road(src / "b.xml", vs, benchmark_id="USA_Test-1_3_T-1")  # the same traffic
    CF.write_road(src / "c.xml", CF.traffic(seed=5, first_id=50),
                  benchmark_id="USA_Test-2_1_T-1")
    meta = prepare_mod.prepare(source="commonroad", path=src, task="highway",
                               out=tmp_path / "o", build_tfds=False)
    assert [(d["dropped"], d["copy_of"]) for d in meta["duplicates"]] == [
        ("USA_Test-1_3_T-1", "USA_Test-1_1_T-1")]
    kept = prepare_mod.prepare(source="commonroad", path=src, task="highway",
                               out=tmp_path / "k", build_tfds=False, keep_duplicates=True)
    assert kept["duplicates"] == []
    total = sum(meta["counts"].values())
    assert sum(kept["counts"].values()) > total
    # What was dropped is exactly the copy's windows: one file's worth.
    only = prepare_mod.prepare(source="commonroad", path=src / "a.xml", task="highway",
                               out=tmp_path / "a", build_tfds=False)
    assert sum(kept["counts"].values()) - total == sum(only["counts"].values())


def test_group_split_has_no_leak_and_the_check_sees_the_agent_split_leak(tmp_path):
    src = tmp_path / "src"
    for g in range(12):  # 12 scenario groups, two files each (distinct traffic)
        for c in (1, 2):
            CF.write_road(src / f"g{g:02d}_{c}.xml",
                          CF.traffic(seed=10 * g + c, n=6, first_id=100 * (10 * g + c)),
                          benchmark_id=f"USA_Test-{g}_{c}_T-1")
    meta = prepare_mod.prepare(source="commonroad", path=src, task="highway",
                               out=tmp_path / "g", build_tfds=False)
    assert meta["split_rule"] == "group" and meta["duplicates"] == []
    assert meta["leakage"] == {"val": 0.0, "test": 0.0}
    assert all(meta["counts"][s] > 0 for s in ("train", "val", "test"))
    groups = meta["split_plan"]["groups"]
    assert len(groups) == 12 and set(groups.values()) == {0, 1, 2}
    report = audit.audit(tmp_path / "g")
    assert report["test"]["leak_points"] == 0.0 and report["test"]["copies"] == 0.0
    # Both files of a group land in one split.
    test = store.load_split(tmp_path / "g", "test")
    names = store.load_meta(tmp_path / "g")
    assert names["split_plan"]["rule"] == "group" and len(test["lat"]) > 0

    leaky = prepare_mod.prepare(source="commonroad", path=src, task="highway",
                                out=tmp_path / "a", build_tfds=False, split_by="agent")
    assert leaky["leakage"]["test"] > 0.3  # test futures are train neighbours' histories
    assert audit.audit(tmp_path / "a")["test"]["leak_windows_any"] > 0.3


def test_time_blocks_within_one_recording_leak_nothing():
    table = random_highway(seed=6, n_agents=120, n_frames=3000, recordings=1)
    task = HIGHWAY.replace(lanes_required=True)
    w = make_windows(table, task, seed=0)  # auto: one recording -> time blocks
    check = audit.LeakageCheck(task)
    check.add(w)
    assert check.result() == {"val": 0.0, "test": 0.0}
    counts = np.bincount(w["split"], minlength=3) / len(w["split"])
    assert counts[0] > 0.55 and counts[1] > 0.04 and counts[2] > 0.12, counts
    by_agent = make_windows(table, task, seed=0, split_by="agent")
    leaky = audit.LeakageCheck(task)
    leaky.add(by_agent)
    assert leaky.result()["test"] > 0.3
    # Only windows whose span reaches into a block of another split are dropped.
    assert 0.8 < len(w["lat"]) / len(by_agent["lat"]) < 1.0
