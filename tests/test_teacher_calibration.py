"""Map facts from the lanelet network, the teacher's params/map options, its constant
velocity (evaluate's baseline function) and the calibration search, on fixtures."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cotdrive_jax.baselines import constant_velocity
from cotdrive_jax.data import prepare as prepare_mod
from cotdrive_jax.data import store
from cotdrive_jax.data.readers.lanelets import RoadNetwork, parse_lanelets
from cotdrive_jax.text import calibrate
from cotdrive_jax.text.dialogue import parse_annotation
from cotdrive_jax.text.facts import facts_from_split
from cotdrive_jax.text.map_facts import MapIndex
from cotdrive_jax.text.teachers import get_teacher
from cotdrive_jax.text.teachers.analytic_params import AnalyticParams
from tests import commonroad_fixtures as CF

ANGLE, OFFSET = -44.0, (300.0, -50.0)


def _point(net, s, lane):  # s along the road, lane centre (lane 1 leftmost) -> map point
    x, y = CF._place(s, -(lane - 0.5) * CF.LANE_W, ANGLE, OFFSET)
    return float(x), float(y)


def test_lane_context_of_the_fixture_road(tmp_path):
    path = CF.write_road(tmp_path / "a.xml", [], lanes=3, angle_deg=ANGLE, offset=OFFSET)
    net = RoadNetwork(parse_lanelets(path))
    # from_road inverts to_road.
    x, y = _point(net, 123.0, 2)
    s, d, _ = net.to_road(np.array([x]), np.array([y]), np.zeros(1), np.ones(1, int))
    back = net.from_road(s, d, 1)
    assert (float(back[0][0]), float(back[1][0])) == pytest.approx((x, y), abs=1e-6)
    mid = net.context_at(*_point(net, 50.0, 2))
    assert (mid.lanes, mid.lane, mid.on_ramp, mid.auxiliary) == (3, 2, False, False)
    assert mid.right_ramp_m is None and mid.lane_ends_m is None
    assert mid.map_ahead_m == pytest.approx(350.0, abs=0.5) and mid.speed_limit is None
    right = net.context_at(*_point(net, 50.0, 3))
    assert right.right_ramp_m == pytest.approx(150.0, abs=0.5) and right.lanes_ahead == 4
    ramp = net.context_at(*_point(net, 50.0, 4))
    assert ramp.on_ramp and ramp.ramp_joins_m == pytest.approx(150.0, abs=0.5)
    aux = net.context_at(*_point(net, 300.0, 4))
    assert (aux.lanes, aux.lane, aux.auxiliary) == (4, 4, True)
    assert net.context_at(*_point(net, 50.0, 6)) is None  # off the map


@pytest.fixture(scope="module")
def windows(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cr")
    vs = CF.traffic(seed=3, n=8, lanes=3)
    vs.append(CF.Vehicle(90, 60.0, 18.0, CF.change_lane(4, 3, at_s=6.0), steps=150))  # ramp
    CF.write_road(tmp / "src" / "a.xml", vs, lanes=3)
    prepare_mod.prepare(source="commonroad", path=tmp / "src", task="highway",
                        out=tmp / "w", build_tfds=False, split_by="time")
    return tmp / "w"


def _split(windows):
    for split in ("train", "test", "val"):
        if store.has_split(windows, split) and store.split_len(windows, split):
            return split
    raise AssertionError("no windows")


def test_map_index_finds_every_window_and_the_teacher_states_it(windows):
    split = _split(windows)
    task = store.task_from_meta(store.load_meta(windows))
    a = store.load_split(windows, split)
    idx = np.arange(len(a["lat"]))
    facts = facts_from_split(a, task, idx)
    index = MapIndex(windows)
    maps = [index.for_facts(f) for f in facts]
    assert all(m is not None for m in maps)
    assert {m.lanes for m in maps if not m.on_ramp} <= {3, 4}
    assert any(m.lanes == 3 for m in maps) and any(m.on_ramp for m in maps)  # vehicle 90
    plain = get_teacher("analytic", map=False)
    aware = get_teacher("analytic", map=str(windows))
    assert aware.version.endswith("+map") and not plain.version.endswith("+map")
    for f in facts[:5]:
        text = aware.annotate(f).annotation
        parse_annotation(text, horizons=f.horizons_s)  # the layout still parses
        assert "Map: " in text and "lanes" in text
        assert "Map: " not in plain.annotate(f).annotation


def test_facts_carry_the_constant_velocity_baselines_velocity(windows):
    split = _split(windows)
    task = store.task_from_meta(store.load_meta(windows))
    a = store.load_split(windows, split)
    f = facts_from_split(a, task, [0])[0]
    cv = constant_velocity(hist=a["hist"][:1], hist_valid=a["hist_valid"][:1], fut_steps=1,
                           dt=task.dt)[0, 0]
    assert f.target.cv_vx == pytest.approx(cv[0] / task.dt, abs=1e-3)
    assert f.target.cv_vy == pytest.approx(cv[1] / task.dt, abs=1e-3)


def test_params_file_option_and_unknown_options(tmp_path):
    path = tmp_path / "calib.json"
    path.write_text(json.dumps({"params": {"lane_cue_mps": 0.7, "seen_change_max_s": None,
                                           "mobil": {"politeness": 0.1}}}))
    t = get_teacher("analytic", params=str(path), weak_cue_mps=0.3)
    assert t.params.lane_cue_mps == 0.7 and t.params.seen_change_max_s == float("inf")
    assert t.params.mobil.politeness == 0.1 and t.params.weak_cue_mps == 0.3
    assert t.version != get_teacher("analytic").version
    with pytest.raises(ValueError, match="unknown analytic teacher options"):
        get_teacher("analytic", lane_cue=1.0)


def test_calibration_search_improves_its_score_and_writes_params(windows, tmp_path):
    split = _split(windows)
    problem = calibrate.Problem(windows, split, None, True)
    start = AnalyticParams(lane_cue_mps=5.0)  # never sees a drift: a poor start
    grid = {"lane_cue_mps": (5.0, 0.2), "future_cv": (False, True)}
    fitted, trace = calibrate.search(problem, start, grid=grid, log=lambda *_: None)
    assert trace[-1]["score"] >= trace[0]["score"]
    assert problem.evaluate(fitted)["score"] == trace[-1]["score"]
    d = calibrate.params_dict(fitted)
    assert json.loads(json.dumps(d))["seen_change_max_s"] is None  # inf as null


def test_joint_objective_penalises_the_second_folders_lateral_shortfall(windows, tmp_path):
    split = _split(windows)
    one = calibrate.Problem(windows, split, None, True)
    p = AnalyticParams()
    e = one.evaluate(p)
    lat = e["lateral"]["kappa"]
    above = calibrate.Joint(one, [one], lat_floor=lat - 0.1, penalty=10.0).evaluate(p)
    assert above["score"] == e["score"] and above["also_lat_kappa"] == [round(lat, 4)]
    below = calibrate.Joint(one, [one], lat_floor=lat + 0.1, penalty=10.0).evaluate(p)
    assert below["score"] == pytest.approx(e["score"] - 1.0, abs=2e-4)
    # The search starts from START, whatever the defaults are.
    assert calibrate.params_dict(calibrate.start_params()) == calibrate._jsonable(
        calibrate.START)


def test_calibrate_cli_with_a_second_folder_writes_both_evaluations(windows, tmp_path,
                                                                    monkeypatch):
    out = tmp_path / "calib.json"
    split = _split(windows)
    monkeypatch.setattr(calibrate, "GRID", {"lane_cue_mps": (0.2, 0.8)})
    assert calibrate.main(["--windows", str(windows), "--also", str(windows), "--out",
                           str(out), "--split", split, "--limit", "0",
                           "--eval-split", split]) == 0
    d = json.loads(out.read_text())
    assert d["also"] == [str(windows)] and d["also_lat_floor"] == 0.72
    assert len(d["eval"]["folders"]) == 2 and "also" in d["fit"]["fitted"]
    assert d["start_params"] == calibrate.params_dict(calibrate.start_params())


def test_map_is_on_by_default_where_the_windows_have_a_lanelet_map(windows, tmp_path):
    from cotdrive_jax.text import agreement
    from cotdrive_jax.text import build_dataset as bd
    from cotdrive_jax.text.jsonl import read_jsonl
    from cotdrive_jax.text.teachers.analytic import with_default_map
    from tests.window_fixtures import small_task, write_prepared

    assert with_default_map("analytic", {}, windows)["map"] == str(windows.resolve())
    assert with_default_map("analytic", {"map": False}, windows) == {"map": False}
    assert with_default_map("openai", {}, windows) == {}
    plain = write_prepared(tmp_path / "plain", small_task("highway"), {"test": 3}, seed=1)
    assert with_default_map("analytic", {"x": 1}, plain) == {"x": 1}  # no lanelet map
    assert not get_teacher("analytic", map="False").version.endswith("+map")

    split = _split(windows)
    default = bd.build_text_dataset(windows=windows, out=tmp_path / "t1", limit=3,
                                    splits=(split,), progress=False)
    off = bd.build_text_dataset(windows=windows, out=tmp_path / "t2", limit=3,
                                splits=(split,), progress=False,
                                teacher_options={"map": "False"})
    assert default["request"]["teacher_version"].endswith("+map")
    assert default["request"]["teacher_options"]["map"] == str(windows.resolve())
    assert not off["request"]["teacher_version"].endswith("+map")
    on_recs = read_jsonl(tmp_path / "t1" / f"{split}.jsonl")
    off_recs = read_jsonl(tmp_path / "t2" / f"{split}.jsonl")
    assert all("Map: " in r["annotation"] for r in on_recs)
    assert not any("Map: " in r["annotation"] for r in off_recs)

    for opts, tag in (([], True), (["--option", "map=False"], False)):
        js = tmp_path / f"agree{tag}.json"
        agreement.main(["--windows", str(windows), "--split", split, "--limit", "3",
                        "--json", str(js), *opts])
        assert json.loads(js.read_text())["teacher_version"].endswith("+map") is tag
