"""SUMO scenes: determinism, highD / ApolloScape files, errors, atomic output."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from cotdrive_jax.data import simulate as S
from cotdrive_jax.data import sumo_run as run
from cotdrive_jax.data import sumo_scenarios as sc
from cotdrive_jax.data import writers as W
from cotdrive_jax.data.readers.apolloscape import read_apolloscape
from cotdrive_jax.data.readers.highd import read_highd
from cotdrive_jax.data.tracks import AgentType, TrackTable
from tests.fixtures import have_sumo

# highD v1.0 column names, written out here independently of writers.py.
HIGHD_TRACKS = (
    "frame,id,x,y,width,height,xVelocity,yVelocity,xAcceleration,yAcceleration,"
    "frontSightDistance,backSightDistance,dhw,thw,ttc,precedingXVelocity,precedingId,"
    "followingId,leftPrecedingId,leftAlongsideId,leftFollowingId,rightPrecedingId,"
    "rightAlongsideId,rightFollowingId,laneId"
).split(",")
HIGHD_TRACKS_META = (
    "id,width,height,initialFrame,finalFrame,numFrames,class,drivingDirection,"
    "traveledDistance,minXVelocity,maxXVelocity,meanXVelocity,minDHW,minTHW,minTTC,"
    "numLaneChanges"
).split(",")
HIGHD_RECORDING_META = (
    "id,frameRate,locationId,speedLimit,month,weekDay,startTime,duration,"
    "totalDrivenDistance,totalDrivenTime,numVehicles,numCars,numTrucks,upperLaneMarkings,"
    "lowerLaneMarkings"
).split(",")


def _files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------- SUMO runs


@pytest.fixture(scope="module")
def highway_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("highway")
    tables = {}
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        tables[name] = S.run_highway(root / name, 1.0, seed, progress=False)
    # The old single-carriageway scene (--one-direction).
    tables["one"] = S.run_highway(root / "one", 1.0, 3, both_directions=False, progress=False)
    return root, tables


@pytest.fixture(scope="module")
def urban_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("urban")
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        # Through the CLI, which also covers argument parsing.
        assert S.main(["urban", "--minutes", "1", "--seed", str(seed), "--out",
                       str(root / name), "--no-progress"]) == 0
    return root


@pytest.mark.sumo
@pytest.mark.slow
def test_highway_same_seed_same_bytes(highway_runs):
    root, _ = highway_runs
    a, b, c = (_files(root / n) for n in "abc")
    assert set(a) >= {"01_tracks.csv", "01_tracksMeta.csv", "01_recordingMeta.csv",
                      "simulation.json"}
    assert a == b
    assert a["01_tracks.csv"] != c["01_tracks.csv"]
    assert _files(root / "one")["01_tracks.csv"] != a["01_tracks.csv"]


def _highd_files(d: Path):
    tracks = pd.read_csv(d / "01_tracks.csv")
    meta = pd.read_csv(d / "01_tracksMeta.csv")
    rec = pd.read_csv(d / "01_recordingMeta.csv")
    upper = [float(v) for v in rec["upperLaneMarkings"][0].split(";")]
    lower = [float(v) for v in rec["lowerLaneMarkings"][0].split(";")]
    tracks = tracks.merge(meta[["id", "drivingDirection"]], on="id", how="left")
    return tracks, meta, rec, upper, lower


def _check_highd_common(d: Path, tracks, meta, rec):
    """What every simulated highD recording has, whatever its carriageways."""
    assert list(tracks.columns[:-1]) == HIGHD_TRACKS
    assert list(meta.columns) == HIGHD_TRACKS_META
    assert list(rec.columns) == HIGHD_RECORDING_META
    assert len(rec) == 1 and rec["frameRate"][0] == 10 and rec["duration"][0] == 60.0
    # 1-based frames and ids, one contiguous track per id, rows ordered by id then frame.
    assert tracks["frame"].min() == 1 and tracks["frame"].max() == 600
    assert tracks["id"].min() == 1 and sorted(meta["id"]) == list(range(1, len(meta) + 1))
    assert (np.diff(tracks["id"]) >= 0).all()
    for _, g in tracks.groupby("id"):
        assert (np.diff(g["frame"]) == 1).all()
    # Rich enough: lane changes, braking, acceleration, cars and trucks.
    assert meta["numLaneChanges"].sum() >= 1
    ax = tracks["xAcceleration"] * np.where(tracks["drivingDirection"] == 1, -1, 1)
    assert ax.min() < -1.0 and ax.max() > 0.5
    assert set(meta["class"]) == {"Car", "Truck"}
    assert rec["numTrucks"][0] >= 1 and rec["numCars"][0] >= 1
    # meta agrees with tracks
    m = meta.set_index("id")
    g = tracks.groupby("id")
    assert (g["frame"].min() == m["initialFrame"]).all()
    assert (g["frame"].size() == m["numFrames"]).all()
    lc = g["laneId"].apply(lambda s: int((np.diff(s.to_numpy()) != 0).sum()))
    assert (lc == m["numLaneChanges"]).all()
    # neighbours: preceding/following are mutual, in the same lane and carriageway, and
    # ahead in the direction of travel (direction 1 travels -x).
    p = tracks[tracks["precedingId"] > 0]
    q = p.merge(tracks, left_on=["frame", "precedingId"], right_on=["frame", "id"],
                suffixes=("", "_p"))
    assert len(q) == len(p)
    assert (q["followingId_p"] == q["id"]).all() and (q["laneId_p"] == q["laneId"]).all()
    assert (q["drivingDirection_p"] == q["drivingDirection"]).all()
    d1 = q["drivingDirection"] == 1
    gap = np.where(d1, q["x"] - (q["x_p"] + q["width_p"]), q["x_p"] - (q["x"] + q["width"]))
    assert np.allclose(np.maximum(gap, 0.01), q["dhw"], atol=0.02)
    # simulation.json
    info = json.loads((d / "simulation.json").read_text())
    assert info["params"]["seed"] == 3 and info["sumo_version"]
    assert info["warmup_s"] == 120.0 and info["recorded_s"] == 60.0
    assert info["counts"]["vehicles"] == len(meta)
    assert info["counts"]["lane_changes"] == int(meta["numLaneChanges"].sum())
    return info


@pytest.mark.sumo
@pytest.mark.slow
def test_highway_files_are_highd(highway_runs):
    root, tables = highway_runs
    tracks, meta, rec, upper, lower = _highd_files(root / "a")
    info = _check_highd_common(root / "a", tracks, meta, rec)
    assert info["params"]["both_directions"] is True
    # Both carriageways, as highD: direction 1 (upper) travels -x, direction 2 +x.
    assert set(meta["drivingDirection"]) == {1, 2}
    d1 = tracks["drivingDirection"] == 1
    assert (tracks["xVelocity"][d1] <= 0).all() and (tracks["xVelocity"][~d1] >= 0).all()
    assert (tracks["xVelocity"][d1] < 0).mean() > 0.99
    assert (tracks["xVelocity"][~d1] > 0).mean() > 0.99
    assert len(upper) == len(lower) == 5  # 3 main lanes + an acceleration lane each
    assert upper[0] == 8.5 and max(upper) < min(lower)
    yc = tracks["y"] + tracks["height"] / 2
    assert ((yc[d1] > upper[0]) & (yc[d1] < upper[-1])).all()
    assert ((yc[~d1] > lower[0]) & (yc[~d1] < lower[-1])).all()
    # laneIds from the top: 2 (direction 1's acceleration lane, its rightmost) .. 5 | the
    # median 6 | 7 .. 10 (direction 2's acceleration lane).
    assert set(tracks["laneId"][d1]) <= {2, 3, 4, 5} and 2 in set(tracks["laneId"][d1])
    assert set(tracks["laneId"][~d1]) <= {7, 8, 9, 10} and 10 in set(tracks["laneId"][~d1])
    # The returned table: highD's normalised frame, lane_sign per direction, 10 Hz.
    t = tables["a"]
    assert t.frame_rate == 10.0
    td1 = t["direction"] == 1
    assert set(np.unique(t["direction"])) == {1, 2}
    assert set(np.unique(t["lane_sign"][td1])) == {-1}
    assert set(np.unique(t["lane_sign"][~td1])) == {1}
    assert t.meta["lane_markings"][1] == {"upper": upper, "lower": sorted(-v for v in lower)}
    assert t.meta["carriageways"][1]["acceleration_lane"] == 2
    assert t.meta["carriageways"][2]["lane_ids"] == [10, 9, 8, 7]


@pytest.mark.sumo
@pytest.mark.slow
def test_highway_one_direction_is_the_old_scene(highway_runs):
    root, tables = highway_runs
    d = root / "one"
    tracks, meta, rec, upper, lower = _highd_files(d)
    info = _check_highd_common(d, tracks, meta, rec)
    assert info["params"]["both_directions"] is False
    # Direction 2 (lower carriageway, +x), positive image coordinates below the upper lines.
    assert set(meta["drivingDirection"]) == {2}
    assert (tracks["xVelocity"] > 0).all()
    assert len(upper) == 4 and len(lower) == 5  # 3 main lanes; + acceleration lane
    assert max(upper) < min(lower)
    yc = tracks["y"] + tracks["height"] / 2
    assert (yc > lower[0]).all() and (yc < lower[-1]).all()
    # laneIds: 6, 7, 8 main lanes (top = leftmost), 9 the acceleration lane.
    assert set(tracks["laneId"]) <= {6, 7, 8, 9} and 9 in set(tracks["laneId"])
    # The returned table follows tracks.py: SUMO lane index, lane_sign -1, 10 Hz.
    t = tables["one"]
    assert t.frame_rate == 10.0 and set(np.unique(t["lane_sign"])) == {-1}
    assert set(np.unique(t["lane"])) <= {0, 1, 2, 3} and set(np.unique(t["direction"])) == {2}
    assert t.meta["lane_markings"][1] == [0.0, -3.5, -7.0, -10.5, -14.0]


def _moves(t):
    """Per consecutive row pair of a track: +1 moved right, -1 left, 0 same lane."""
    same = t["agent"][1:] == t["agent"][:-1]
    return np.sign(np.diff(t["lane"].astype(int)) * t["lane_sign"][1:])[same]


@pytest.mark.sumo
@pytest.mark.slow
def test_highway_read_back_with_highd_reader(highway_runs):
    root, tables = highway_runs
    # Both carriageways: the reader gives the returned table back (two decimals).
    sim = tables["a"]
    got = read_highd(root / "a" / "01_tracks.csv")
    assert len(got) == len(sim)
    assert (got["agent"] == sim["agent"]).all() and (got["frame"] == sim["frame"]).all()
    for c in ("x", "y"):
        assert np.abs(got[c] - sim[c]).max() < 0.011, c
    for c in ("lane", "lane_sign", "direction", "agent_type"):
        assert (got[c] == sim[c]).all(), c
    assert np.abs(got["speed"] - sim["speed"]).max() < 0.02
    dh = (got["heading"] - sim["heading"] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(dh).max() < 0.01
    assert np.allclose(got["length"], sim["length"], atol=0.006)
    assert got.meta["lane_markings"] == sim.meta["lane_markings"]
    assert (_moves(got) == _moves(sim)).all()
    # One carriageway (the old scene): the world y is offset by the image's y0.
    sim = tables["one"]
    got = read_highd(root / "one" / "01_tracks.csv")
    assert len(got) == len(sim)
    assert (got["agent"] == sim["agent"]).all() and (got["frame"] == sim["frame"]).all()
    _, lower, y0 = W.highd_markings(sim.meta["lane_markings"][1], sim.meta["num_main_lanes"])
    assert np.abs(got["x"] - sim["x"]).max() < 0.011
    assert np.abs(got["y"] - (sim["y"] - y0)).max() < 0.011  # reader: y_world = -y_image
    first_lower, n_lower = 4 + 2, len(lower) - 1
    assert (got["lane"] == first_lower + (n_lower - 1 - sim["lane"])).all()
    assert set(np.unique(got["lane_sign"])) == {1}
    assert np.abs(got["speed"] - sim["speed"]).max() < 0.02
    assert (got["agent_type"] == sim["agent_type"]).all()
    assert np.allclose(got["length"], sim["length"], atol=0.006)
    # "moved right" agrees: (lane_later - lane_now) * lane_sign has the same sign.
    assert (_moves(got) == _moves(sim)).all()


@pytest.mark.sumo
@pytest.mark.slow
def test_highway_without_ramp_four_lanes(tmp_path):
    t = S.run_highway(tmp_path / "h", 0.3, 1, lanes=4, on_ramp=False, warmup_s=60.0,
                      both_directions=False, progress=False)
    rec = pd.read_csv(tmp_path / "h" / "01_recordingMeta.csv")
    upper = rec["upperLaneMarkings"][0].split(";")
    lower = rec["lowerLaneMarkings"][0].split(";")
    assert len(upper) == len(lower) == 5
    tracks = pd.read_csv(tmp_path / "h" / "01_tracks.csv")
    assert set(tracks["laneId"]) <= {7, 8, 9, 10}  # 1 + 4 upper lanes + median, then 4
    assert t.meta["acceleration_lane"] is None and set(np.unique(t["lane"])) <= {0, 1, 2, 3}
    assert t.meta["lane_markings"][1] == [0.0, -3.5, -7.0, -10.5, -14.0]


@pytest.mark.sumo
@pytest.mark.slow
def test_urban_same_seed_same_bytes_and_apolloscape(urban_runs):
    a, b, c = (_files(urban_runs / n) for n in "abc")
    assert "01_urban.txt" in a and a == b
    assert a["01_urban.txt"] != c["01_urban.txt"]
    rows = np.loadtxt(urban_runs / "a" / "01_urban.txt")
    assert rows.ndim == 2 and rows.shape[1] == 10
    types = set(rows[:, 2].astype(int))
    assert {1, 3, 4} <= types and types <= {1, 2, 3, 4}
    frame, oid = rows[:, 0].astype(int), rows[:, 1].astype(int)
    assert frame.min() == 1 and frame.max() == 120  # 2 Hz for 60 s
    order = np.lexsort((oid, frame))
    assert (order == np.arange(len(rows))).all()  # sorted by frame then id
    assert (np.abs(rows[:, 9]) <= np.pi + 1e-3).all()
    info = json.loads((urban_runs / "a" / "simulation.json").read_text())
    assert info["params"]["scenario"] == "urban" and info["frame_rate"] == 2.0
    # --minutes 1: 60 s recorded after 60 s of warm-up, 119.5 s stepped in all.
    assert info["recorded_s"] == 60.0 and info["warmup_s"] == 60.0
    assert info["simulated_s"] == pytest.approx(119.5)
    assert "sumo/urban.con.xml" in info["files"]


@pytest.mark.sumo
@pytest.mark.slow
def test_urban_read_back_with_apolloscape_reader(urban_runs):
    t = read_apolloscape(urban_runs / "a" / "01_urban.txt")
    kinds = set(np.unique(t["agent_type"]))
    assert {int(AgentType.CAR), int(AgentType.PEDESTRIAN), int(AgentType.BICYCLE)} <= kinds


@pytest.mark.sumo
@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 4])
def test_urban_traffic_keeps_flowing_and_turning(seed):
    # 5 recorded minutes (6 simulated): the old crossing (shared left/straight lanes,
    # cyclists turning left across the car lanes, 1100 cars/h) had locked up by then:
    # 85-95 % of the vehicles standing, median speed 0, teleports.
    t = S.simulate_urban(5.0, seed, progress=False)
    vehicle = np.isin(t["agent_type"], [int(AgentType.CAR), int(AgentType.TRUCK),
                                        int(AgentType.BUS)])
    late = t["frame"] > 3 * 60 * S.URBAN_RATE_HZ  # the last two recorded minutes
    speed = t["speed"][vehicle & late]
    assert len(speed) > 500
    assert np.median(speed) > 5.0, np.median(speed)
    assert np.mean(speed < 0.1) < 0.25, np.mean(speed < 0.1)
    assert t.meta["counts"]["teleports"] == 0 and t.meta["counts"]["colliding_vehicles"] == 0
    # Nobody waits inside the junction for long: at most 4 vehicles in its box at once.
    frames = t["frame"][vehicle & late]
    inside = (np.abs(t["x"]) < 12.0) & (np.abs(t["y"]) < 12.0)
    assert np.bincount(frames[inside[vehicle & late]]).max() <= 4
    # Cars turn both ways: heading change beyond 30 deg within 3 s (6 frames at 2 Hz).
    keys = t.track_keys()
    i = np.flatnonzero((keys[6:] == keys[:-6]) & (t["agent_type"][:-6] == int(AgentType.CAR)))
    turn = (t["heading"][i + 6] - t["heading"][i] + np.pi) % (2 * np.pi) - np.pi
    left = np.unique(t["agent"][i[turn > np.deg2rad(30)]])
    right = np.unique(t["agent"][i[turn < -np.deg2rad(30)]])
    assert len(left) >= 3 and len(right) >= 3, (len(left), len(right))
    counts = t.meta["counts"]
    assert counts["departures_turning_left"] > 0 and counts["departures_turning_right"] > 0


def test_urban_network_lane_use(tmp_path):
    """Dedicated left-turn lane, straight/right lanes, no left turn from the bike lane."""
    if not have_sumo():
        pytest.skip("SUMO not installed")
    import xml.etree.ElementTree as ET

    for lanes in (1, 2, 3):
        (tmp_path / str(lanes)).mkdir()
        net = sc.write_urban_network(sc.UrbanLayout(lanes_per_arm=lanes), tmp_path / str(lanes))
        root = ET.parse(net).getroot()
        dirs: dict[tuple[str, int], set[str]] = {}
        for c in root.iter("connection"):
            if c.get("from") in {f"{a}C" for a in sc.ARMS} and c.get("dir") in "lsr":
                dirs.setdefault((c.get("from"), int(c.get("fromLane"))), set()).add(c.get("dir"))
        for arm in sc.ARMS:
            got = {ln: dirs.get((f"{arm}C", ln), set()) for ln in range(1, 2 + lanes)}
            want = {1: {"r", "s"}}  # the bike lane
            if lanes == 1:
                want[2] = {"r", "s", "l"}
            else:
                want.update({ln: {"s"} for ln in range(2, 1 + lanes)})
                want[2] |= {"r"}
                want[1 + lanes] = {"l"}
            assert got == want, (lanes, arm, got)
        tls = next(root.iter("tlLogic"))
        assert tls.get("type") == "actuated"
    assert "urban.con.xml" in {p.name for p in (tmp_path / "2").iterdir()}


def test_urban_routes_turn_shares(tmp_path):
    layout = sc.UrbanLayout()
    demand = sc.UrbanDemand(cars_per_h=3600.0, bikes_per_h=1800.0, buses_per_h=0.0,
                            trucks_per_h=0.0, peds_per_h=360.0)
    path, summary = sc.write_urban_routes(layout, demand, 600.0, np.random.default_rng(0),
                                          tmp_path)
    text = path.read_text()
    import re

    moves = {"car": {}, "bike": {}}
    for kind, fr, to in re.findall(r'type="(car|bike)"[^>]*><route edges="(\w)C C(\w)"', text):
        turn = {1: "left", 2: "straight", 3: "right"}[(sc.ARMS.index(to) - sc.ARMS.index(fr)) % 4]
        moves[kind][turn] = moves[kind].get(turn, 0) + 1
    n_car = sum(moves["car"].values())
    assert n_car == summary["departures_car"] > 500
    # Cars: 25 % right, 50 % straight, 25 % left (the default shares).
    assert abs(moves["car"]["left"] / n_car - 0.25) < 0.05
    assert abs(moves["car"]["straight"] / n_car - 0.5) < 0.05
    # Cyclists never turn left; no U-turns for anybody.
    assert "left" not in moves["bike"] and moves["bike"]["right"] > 0
    assert not re.search(r'edges="(\w)C C\1"', text)
    assert summary["departures_turning_left"] == moves["car"]["left"]


def test_cli_summary_says_recorded_and_warmup_seconds():
    t = TrackTable({k: np.zeros(0) for k in ("recording", "agent", "frame", "t", "x", "y",
                                             "heading", "speed", "accel", "lane",
                                             "lane_sign", "agent_type", "length", "width")},
                   {"frame_rate": 2.0, "simulated_s": 119.5, "warmup_s": 60.0,
                    "duration_s": 60.0, "wall_s": 0.5})
    line = S.summary_line(t)
    assert line.startswith("recorded 60 s (120 frames at 2 Hz) after 60 s warm-up")
    assert "120 s simulated" in line


def test_sumo_not_found_error(monkeypatch, tmp_path):
    monkeypatch.setattr(sc, "_sumo_package_home", lambda: None)
    monkeypatch.delenv("SUMO_HOME", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))  # nothing there
    with pytest.raises(sc.SumoNotFoundError) as e:
        sc.find_binary("netconvert")
    msg = str(e.value)
    assert "pip install eclipse-sumo libsumo" in msg and "SUMO_HOME is unset" in msg
    with pytest.raises(sc.SumoNotFoundError):
        S.simulate_highway(0.1, 0, progress=False)
    with pytest.raises(sc.SumoNotFoundError):
        S.run_urban(tmp_path / "out", 0.1, 0, progress=False)
    assert not (tmp_path / "out").exists()
    monkeypatch.setenv("SUMO_HOME", str(tmp_path / "nowhere"))
    with pytest.raises(sc.SumoNotFoundError, match="has no bin/sumo"):
        sc.find_binary("sumo")


@pytest.mark.sumo
@pytest.mark.slow
def test_crash_mid_write_leaves_no_output(monkeypatch, tmp_path):
    real = W._to_csv
    calls = []

    def flaky(df, path, **kw):
        calls.append(path)
        if len(calls) == 2:
            raise OSError("disk full (simulated)")
        real(df, path, **kw)

    monkeypatch.setattr(W, "_to_csv", flaky)
    out = tmp_path / "scene"
    with pytest.raises(OSError, match="simulated"):
        S.run_highway(out, 0.2, 0, warmup_s=20.0, progress=False)
    assert len(calls) == 2  # the first file was complete when it failed
    assert not out.exists()
    assert all(p.name.startswith(".") for p in tmp_path.iterdir())  # temp names only
    # An existing output (one this package wrote: it has the marker) survives a failed
    # rewrite untouched.
    from cotdrive_jax.io_utils import OUTPUT_MARKER

    out.mkdir()
    (out / "keep.txt").write_text("old")
    (out / OUTPUT_MARKER).write_text("")
    calls.clear()
    with pytest.raises(OSError, match="simulated"):
        S.run_highway(out, 0.2, 0, warmup_s=20.0, progress=False)
    assert sorted(p.name for p in out.iterdir()) == sorted([OUTPUT_MARKER, "keep.txt"])
    # A folder of someone else's files is never replaced.
    (out / OUTPUT_MARKER).unlink()
    with pytest.raises(FileExistsError, match="did not write"):
        S.run_highway(out, 0.2, 0, warmup_s=20.0, progress=False)
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


# --------------------------------------------------------------------------- writers


def _table(rows, markings, **meta):
    cols = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    n = len(rows)
    cols.setdefault("recording", np.ones(n, np.int32))
    cols.setdefault("t", cols["frame"] / 10.0)
    for k, v in (("heading", 0.0), ("accel", 0.0), ("lane_sign", -1),
                 ("agent_type", int(AgentType.CAR)), ("width", 2.0)):
        cols.setdefault(k, np.full(n, v))
    return TrackTable(cols, {"frame_rate": 10.0, "lane_markings": {1: markings}, **meta})


def test_highd_writer_conventions(tmp_path):
    # 3 lanes of 3.5 m (lines y = 0 .. -10.5); lane index 0 = rightmost.
    marks = [0.0, -3.5, -7.0, -10.5]
    L = 4.0
    rows = []
    # frame 1: ego (1) in lane 1 at x=50; ahead in same lane (2) at x=80; left lane (3)
    # alongside at x=51 and ahead (4) at x=70; right lane (5) behind at x=30.
    for aid, x, lane, v in ((1, 50.0, 1, 30.0), (2, 80.0, 1, 25.0), (3, 51.0, 2, 31.0),
                            (4, 70.0, 2, 32.0), (5, 30.0, 0, 28.0)):
        y = -(3 - lane - 0.5) * 3.5
        rows.append({"agent": aid, "frame": 1, "x": x, "y": y, "speed": v, "lane": lane,
                     "length": L})
    t = _table(rows, marks, section_length_m=420.0, speed_limit_mps=33.33).sorted()
    dfs = W.highd_tables(t, 1)
    tr = dfs["tracks"].set_index("id")
    upper, lower, y0 = W.highd_markings(marks)
    assert np.allclose(lower, y0 - np.array(marks)) and len(upper) == 4
    assert np.isclose(upper.min(), W.UPPER_TOP_Y) and np.isclose(lower[0] - upper[-1],
                                                                 W.MEDIAN_M)
    # laneIds 6 (left) 7 8 (right); lane index 1 -> 7
    assert tr.loc[1, "laneId"] == 7 and tr.loc[3, "laneId"] == 6 and tr.loc[5, "laneId"] == 8
    # corner = centre - size / 2, image y down
    assert np.isclose(tr.loc[1, "x"], 50.0 - L / 2)
    assert np.isclose(tr.loc[1, "y"], y0 - rows[0]["y"] - 1.0)
    assert tr.loc[1, "width"] == L and tr.loc[1, "height"] == 2.0
    assert tr.loc[1, "precedingId"] == 2 and tr.loc[2, "followingId"] == 1
    assert tr.loc[1, "leftAlongsideId"] == 3 and tr.loc[1, "leftPrecedingId"] == 4
    assert tr.loc[1, "leftFollowingId"] == 0
    assert tr.loc[1, "rightFollowingId"] == 5 and tr.loc[1, "rightPrecedingId"] == 0
    assert tr.loc[3, "rightAlongsideId"] == 1 and tr.loc[5, "leftPrecedingId"] == 1
    dhw = (80.0 - L / 2) - (50.0 + L / 2)
    assert np.isclose(tr.loc[1, "dhw"], dhw) and np.isclose(tr.loc[1, "thw"], dhw / 30.0)
    assert np.isclose(tr.loc[1, "ttc"], dhw / 5.0)
    assert tr.loc[1, "precedingXVelocity"] == 25.0
    assert tr.loc[2, "dhw"] == 0 and tr.loc[2, "ttc"] == 0
    assert np.isclose(tr.loc[1, "frontSightDistance"], 420.0 - 52.0)
    meta = dfs["tracksMeta"].set_index("id")
    assert meta.loc[2, "minDHW"] == -1 and np.isclose(meta.loc[1, "minDHW"], dhw)
    assert meta.loc[3, "minTTC"] == -1  # not closing in on anybody
    # written files: exact header, two decimals
    paths = W.write_highd(t, tmp_path)
    assert [p.name for p in paths] == ["01_tracks.csv", "01_tracksMeta.csv",
                                       "01_recordingMeta.csv"]
    lines = paths[0].read_text().splitlines()
    assert lines[0].split(",") == HIGHD_TRACKS
    assert lines[1].split(",")[2] == "48.00"
    rec = pd.read_csv(paths[2])
    assert rec["lowerLaneMarkings"][0] == ";".join(f"{v:.2f}" for v in lower)


def test_highd_writer_lane_change_and_lateral_signs():
    marks = [0.0, -3.5, -7.0]
    rows = []
    for f in range(1, 21):  # moves from lane 0 (right) to lane 1 (left), +y
        y = -5.25 + 3.5 * (f - 1) / 19
        rows.append({"agent": 1, "frame": f, "x": 10.0 + f, "y": y, "speed": 10.0,
                     "heading": float(np.arctan2(3.5 / 19 * 10, 10.0)), "length": 4.5,
                     "lane": 0 if y < -3.5 else 1})
    t = _table(rows, marks)
    dfs = W.highd_tables(t, 1)
    tr, meta = dfs["tracks"], dfs["tracksMeta"]
    assert list(tr["laneId"].iloc[[0, -1]]) == [6, 5]  # 2+2 road: ids 2, 3 | 5, 6 as highD
    assert (tr["yVelocity"] < 0).all()  # moving left = up the image
    assert meta["numLaneChanges"][0] == 1
    assert np.isclose(meta["traveledDistance"][0], np.hypot(19.0, 3.5), atol=1e-6)


def test_apolloscape_writer(tmp_path):
    rows = [
        {"agent": 2, "frame": 1, "x": 1.0, "y": 2.0, "heading": np.pi / 2, "speed": 1.0,
         "agent_type": int(AgentType.PEDESTRIAN), "length": 0.3, "width": 0.5},
        {"agent": 1, "frame": 2, "x": -3.0, "y": 4.0, "heading": -np.pi, "speed": 5.0,
         "agent_type": int(AgentType.BUS), "length": 12.0, "width": 2.5},
        {"agent": 1, "frame": 1, "x": 3.0, "y": 4.0, "heading": 0.0, "speed": 5.0,
         "agent_type": int(AgentType.BUS), "length": 12.0, "width": 2.5},
        {"agent": 3, "frame": 1, "x": 0.0, "y": 0.0, "heading": 0.1, "speed": 5.0,
         "agent_type": int(AgentType.BICYCLE), "length": 1.7, "width": 0.6},
    ]
    for r in rows:
        r.update(lane=-1, lane_sign=0, accel=0.0)
    t = _table(rows, [0.0, -1.0])
    path = W.write_apolloscape(t, tmp_path / W.apolloscape_name(7))
    assert path.name == "07_urban.txt"
    lines = path.read_text().splitlines()
    assert [ln.split()[:3] for ln in lines] == [["1", "1", "2"], ["1", "2", "3"],
                                                ["1", "3", "4"], ["2", "1", "2"]]
    assert all(len(ln.split()) == 10 for ln in lines)
    assert lines[1].split()[3:] == ["1.000", "2.000", "0.000", "0.300", "0.500", "1.750",
                                    "1.571"]
    assert abs(float(lines[3].split()[9])) == pytest.approx(np.pi, abs=1e-3)


def test_lane_from_y_and_centre():
    marks = [0.0, -3.5, -7.0, -10.5, -14.0]
    assert list(S.lane_from_y(np.array([-1.0, -4.0, -8.0, -12.0, -20.0, 5.0]), marks)) == [
        3, 2, 1, 0, 0, 3]
    # SUMO angle 90 = east: the centre lies half a length behind the front bumper.
    xc, yc, h = run.box_centre(np.array([10.0]), np.array([0.0]), np.array([90.0]), np.array([4.0]))
    assert np.allclose([xc[0], yc[0], h[0]], [8.0, 0.0, 0.0])
    xc, yc, h = run.box_centre(np.array([0.0]), np.array([10.0]), np.array([0.0]), np.array([4.0]))
    assert np.allclose([xc[0], yc[0], h[0]], [0.0, 8.0, np.pi / 2])  # north


def test_renumber_by_first_appearance_then_sumo_id():
    # Rows sorted by (SUMO id, frame): v7 appears first, v3 and v9 tie at frame 5.
    sid = np.array([3, 3, 7, 7, 7, 9])
    frame = np.array([5, 6, 2, 3, 4, 5])
    agent, uniq, new_id = run.renumber(sid, frame)
    assert agent.tolist() == [2, 2, 1, 1, 1, 3]
    assert dict(zip(uniq.tolist(), new_id.tolist(), strict=True)) == {7: 1, 3: 2, 9: 3}


def test_central_difference_is_the_derive_kinematics_scheme():
    from cotdrive_jax.data.tracks import central_difference, derive_kinematics

    keys = np.array([1, 1, 1, 1, 2, 5, 5])
    t = np.array([0.0, 0.1, 0.2, 0.4, 0.0, 1.0, 1.5])
    v = np.array([0.0, 1.0, 4.0, 5.0, 9.0, 2.0, 1.0])
    # One-sided at track ends, central inside, 0 for a single-row track.
    np.testing.assert_allclose(central_difference(keys, t, v),
                               [10.0, 20.0, 4.0 / 0.3, 5.0, 0.0, -2.0, -2.0])
    # derive_kinematics' speed of a motion along +x is the same difference of x.
    x = np.array([0.0, 1.0, 4.0, 5.0, 9.0, 2.0, 3.0])
    kin = derive_kinematics(np.zeros(7, np.int64), keys, t, x, np.zeros(7))
    np.testing.assert_allclose(kin["speed"], central_difference(keys, t, x), rtol=1e-6)
