"""CommonRoad reader: 2020a and 2018b files, both engines, the wrong time-step check."""

from __future__ import annotations

import numpy as np
import pytest

from cotdrive_jax.data.readers import read_commonroad, read_source
from cotdrive_jax.data.tracks import AgentType, TrackError
from tests import fixtures as F


def _agent(table, a):
    m = table["agent"] == a
    return {k: table[k][m] for k in table.columns}


def test_commonroad_io_reads_the_2020a_fixture(tmp_path):
    from commonroad.common.file_reader import CommonRoadFileReader

    scenario, _ = CommonRoadFileReader(str(F.write_commonroad_2020a(tmp_path / "s.xml"))).open()
    assert scenario.dt == pytest.approx(0.1)
    assert sorted(o.obstacle_id for o in scenario.dynamic_obstacles) == [101, 102]
    assert len(scenario.lanelet_network.lanelets) == 1


@pytest.mark.parametrize("writer", [F.write_commonroad_2020a, F.write_commonroad_2018b])
@pytest.mark.parametrize("engine", ["commonroad-io", "xml"])
def test_reads_both_versions_with_both_engines(tmp_path, writer, engine):
    t = read_commonroad(writer(tmp_path / "s.xml"), engine=engine, frame="map")
    assert t.meta["commonroad_engine"] == engine
    assert t.frame_rate == pytest.approx(10.0)
    car, truck = _agent(t, 101), _agent(t, 102)
    assert len(car["frame"]) == 6 and list(car["frame"]) == list(range(6))
    np.testing.assert_allclose(car["x"], 5.0 + 10.0 * 0.1 * np.arange(6))
    np.testing.assert_allclose(car["t"], 0.1 * np.arange(6))
    np.testing.assert_allclose(car["speed"], 10.0)
    np.testing.assert_allclose(truck["y"], 5.25)
    assert car["agent_type"][0] == AgentType.CAR and truck["agent_type"][0] == AgentType.TRUCK
    assert truck["length"][0] == pytest.approx(10.0) and truck["width"][0] == pytest.approx(2.5)
    assert np.all(t["lane"] == 1) and np.all(t["lane_sign"] == 1)  # the one lanelet
    assert t.meta["frame"] == {1: "map"}
    road = read_commonroad(tmp_path / "s.xml", engine=engine)  # frame="auto": a road
    assert road.meta["frame"] == {1: "road"}
    # x along the lanelet's centre line from its start, y to its left (centre y = 3.5).
    np.testing.assert_allclose(_agent(road, 102)["y"], 5.25 - 3.5, atol=1e-9)
    np.testing.assert_allclose(_agent(road, 101)["x"], car["x"], atol=1e-9)


def test_engines_agree(tmp_path):
    p = F.write_commonroad_2018b(tmp_path / "s.xml")
    a, b = read_commonroad(p, engine="commonroad-io"), read_commonroad(p, engine="xml")
    for k in a.columns:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_wrong_time_step_is_refused_with_the_likely_one(tmp_path):
    p = F.write_commonroad_2020a(tmp_path / "s.xml", dt=0.1, true_dt=0.04)
    with pytest.raises(TrackError) as e:
        read_commonroad(p)
    msg = str(e.value)
    assert "s.xml" in msg and "'timeStepSize'" in msg and "row 2" in msg
    assert "likely 0.04 s" in msg


def test_explicit_dt_is_used_without_the_check(tmp_path):
    p = F.write_commonroad_2018b(tmp_path / "s.xml", dt=0.1, true_dt=0.04)
    t = read_commonroad(p, dt=0.04)
    assert t.frame_rate == pytest.approx(25.0)
    assert t.meta["dt_source"] == "explicit"
    np.testing.assert_allclose(_agent(t, 101)["t"], 0.04 * np.arange(6))
    via_registry = read_source("commonroad", p, dt=0.04)
    np.testing.assert_array_equal(via_registry["x"], t["x"])


def test_falls_back_to_xml_when_commonroad_io_refuses(tmp_path):
    p = F.write_commonroad_2018b(tmp_path / "s.xml")
    text = p.read_text()
    # A 2018b obstacle without <initialState>: commonroad-io fails, our parser reads it.
    start = text.index("<initialState>", text.index('<obstacle id="102">'))
    end = text.index("</initialState>", start) + len("</initialState>")
    p.write_text(text[:start] + text[end:])
    with pytest.raises(TrackError, match="commonroad-io cannot read"):
        read_commonroad(p, engine="commonroad-io")
    t = read_commonroad(p)
    assert t.meta["commonroad_engine"] == "xml"
    assert list(_agent(t, 102)["frame"]) == [1, 2, 3, 4, 5]


def test_directory_of_scenarios(tmp_path):
    F.write_commonroad_2020a(tmp_path / "a.xml")
    F.write_commonroad_2018b(tmp_path / "b.xml")
    t = read_source("commonroad", tmp_path)
    assert t.meta["recording_names"] == {1: "DEU_Test-1_1_T-1", 2: "USA_US101-1_1_T-1"}
    assert t.num_tracks() == 4
