"""SUMO highway with both carriageways, as highD: files, reader, windows, labels."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pytest

from cotdrive_jax.data import simulate as S
from cotdrive_jax.data import sumo_scenarios as sc
from cotdrive_jax.data import writers as W
from cotdrive_jax.data.readers.highd import read_highd
from cotdrive_jax.data.tasks import LATERAL, get_task
from cotdrive_jax.data.tracks import AgentType, TrackTable
from cotdrive_jax.data.windows import make_windows

NEIGHBOUR_COLUMNS = ("precedingId", "followingId", "leftPrecedingId", "leftAlongsideId",
                     "leftFollowingId", "rightPrecedingId", "rightAlongsideId",
                     "rightFollowingId")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Two recorded minutes of the default scene (both carriageways), seed 0."""
    d = tmp_path_factory.mktemp("two_directions") / "h"
    sim = S.run_highway(d, 2.0, 0, progress=False)
    tracks = pd.read_csv(d / "01_tracks.csv")
    meta = pd.read_csv(d / "01_tracksMeta.csv")
    rec = pd.read_csv(d / "01_recordingMeta.csv")
    tracks = tracks.merge(meta[["id", "drivingDirection"]], on="id", how="left")
    return {"dir": d, "sim": sim, "got": read_highd(d / "01_tracks.csv"), "tracks": tracks,
            "meta": meta, "rec": rec}


@pytest.fixture(scope="module")
def windows(scene):
    task = get_task("highway")
    return {name: make_windows(scene[name], task, seed=0) for name in ("got", "sim")}


# --------------------------------------------------------------------------- files


@pytest.mark.sumo
@pytest.mark.slow
def test_both_directions_populated(scene):
    counts = scene["meta"]["drivingDirection"].value_counts().to_dict()
    assert set(counts) == {1, 2}
    assert counts[1] >= 60 and counts[2] >= 60, counts
    assert 0.6 < counts[1] / counts[2] < 1.6, counts  # same demand on both by default
    c = scene["sim"].meta["counts"]
    assert (c["vehicles_direction_1"], c["vehicles_direction_2"]) == (counts[1], counts[2])
    assert c["departures_direction_1"] > 0 and c["departures_direction_2"] > 0
    info = json.loads((scene["dir"] / "simulation.json").read_text())
    assert info["params"]["both_directions"] is True
    assert info["params"]["opposite_demand"] == info["params"]["demand"]
    # Each carriageway has its lane changes and merges from its own acceleration lane.
    tr = scene["tracks"]
    for d, acc_lane in ((1, 2), (2, 10)):
        g = tr[tr["drivingDirection"] == d]
        lanes = g.groupby("id")["laneId"]
        assert (lanes.nunique() > 1).sum() >= 5, d
        assert (lanes.first() == acc_lane).sum() >= 2, d  # entered on the acceleration lane


@pytest.mark.sumo
@pytest.mark.slow
def test_image_conventions_per_direction(scene):
    """highD's image frame: y down, direction 1 above travelling -x, direction 2 below
    travelling +x; velocities are the signed image-frame rates of the box's motion."""
    tr = scene["tracks"].copy()
    upper = [float(v) for v in scene["rec"]["upperLaneMarkings"][0].split(";")]
    lower = [float(v) for v in scene["rec"]["lowerLaneMarkings"][0].split(";")]
    assert upper == [8.5, 12.0, 15.5, 19.0, 22.5] and lower == [27.0, 30.5, 34.0, 37.5, 41.0]
    tr["xc"] = tr["x"] + tr["width"] / 2
    tr["yc"] = tr["y"] + tr["height"] / 2
    nxt = tr.groupby("id")[["xc", "yc"]].shift(-1)
    rate = float(scene["rec"]["frameRate"][0])
    for d, lines, sign in ((1, upper, -1), (2, lower, 1)):
        g = tr[tr["drivingDirection"] == d]
        assert ((g["yc"] > lines[0]) & (g["yc"] < lines[-1])).all(), d
        assert (np.sign(g["xVelocity"]) == sign).mean() > 0.99, d
        n = nxt.loc[g.index].dropna()
        vx = (n["xc"] - g.loc[n.index, "xc"]) * rate
        vy = (n["yc"] - g.loc[n.index, "yc"]) * rate
        assert (np.sign(vx) == sign).mean() > 0.99, d
        assert np.median(np.abs(vx - g.loc[n.index, "xVelocity"])) < 0.2, d
        moving = np.abs(vy) > 0.3  # lane changes: yVelocity has the sign of the image motion
        assert moving.sum() > 20
        assert (np.sign(vy[moving]) == np.sign(g.loc[n.index[moving], "yVelocity"])).mean() > 0.95
        # Sight distances: in the direction of travel, so the front one shrinks.
        fs = g.groupby("id")["frontSightDistance"]
        assert (fs.first() >= fs.last()).all(), d
    # Every neighbour id names a vehicle of the same carriageway in that frame.
    key = tr.set_index(["frame", "id"])["drivingDirection"]
    for col in NEIGHBOUR_COLUMNS:
        p = tr[tr[col] > 0]
        other = key.reindex(pd.MultiIndex.from_arrays([p["frame"], p[col]])).to_numpy()
        assert (other == p["drivingDirection"].to_numpy()).all(), col
    # "left" on direction 1 is the next larger laneId (highD: ids grow to its left).
    for col, d, dl in (("leftPrecedingId", 1, 1), ("rightPrecedingId", 1, -1),
                       ("leftPrecedingId", 2, -1), ("rightPrecedingId", 2, 1)):
        p = tr[(tr[col] > 0) & (tr["drivingDirection"] == d)]
        q = p.merge(tr[["frame", "id", "laneId"]], left_on=["frame", col],
                    right_on=["frame", "id"], suffixes=("", "_n"))
        assert len(q) > 50 and (q["laneId_n"] - q["laneId"] == dl).all(), (col, d)


@pytest.mark.sumo
@pytest.mark.slow
def test_sumo_network_has_the_opposite_carriageway(tmp_path):
    """The westbound edges in SUMO's own terms (netconvert's lane shapes): travel -x,
    north of the median, lane 0 (SUMO's rightmost) the northernmost."""
    net = ET.parse(sc.write_highway_network(sc.HighwayLayout(), tmp_path))
    edges = {e.get("id"): e for e in net.getroot().iter("edge")}
    assert {"acc", "d1_acc", "d1_up", "d1_down", "d1_ramp"} <= set(edges)
    lanes = sorted(edges["d1_acc"].iter("lane"), key=lambda ln: int(ln.get("index")))
    ys = []
    for ln in lanes:
        pts = np.array([[float(v) for v in p.split(",")] for p in ln.get("shape").split()])
        assert pts[-1, 0] < pts[0, 0]  # westbound
        ys.append(pts[:, 1].mean())
    layout = sc.HighwayLayout()
    assert len(ys) == 4 and (np.diff(ys) < 0).all()  # index 0 northernmost = rightmost
    assert min(ys) > layout.median and max(ys) < layout.median + 4 * layout.lane_width


# --------------------------------------------------------------------------- reader


@pytest.mark.sumo
@pytest.mark.slow
def test_reader_normalises_both_directions_to_plus_x(scene):
    got = scene["got"]
    moving = got["speed"] > 1.0
    keys = got.track_keys()
    same = keys[1:] == keys[:-1]
    markings = got.meta["lane_markings"][1]
    for d, sign, lines in ((1, -1, markings["upper"]), (2, 1, markings["lower"])):
        m = got["direction"] == d
        assert m.sum() > 1000
        assert (np.cos(got["heading"][m & moving]) > 0.9).all(), d
        dx = np.diff(got["x"])[same & m[1:]]
        assert (dx > 0).mean() > 0.99, d  # travels +x
        assert set(np.unique(got["lane_sign"][m])) == {sign}, d
        # This carriageway's lines, in the frame of its own tracks.
        assert lines == sorted(lines) and len(lines) == 5
        assert (got["y"][m] > lines[0]).all() and (got["y"][m] < lines[-1]).all(), d
    # The simulator's own table is the reader's (to the files' two decimals).
    sim = scene["sim"]
    assert len(sim) == len(got) and (sim["agent"] == got["agent"]).all()
    for c in ("lane", "lane_sign", "direction"):
        assert (sim[c] == got[c]).all(), c
    assert np.abs(sim["x"] - got["x"]).max() < 0.011
    assert np.abs(sim["y"] - got["y"]).max() < 0.011
    assert sim.meta["lane_markings"] == got.meta["lane_markings"]


@pytest.mark.sumo
@pytest.mark.slow
def test_lane_changes_to_the_drivers_left_move_left_on_both_carriageways(scene):
    """Where a track's lane changes, (new - old) * lane_sign < 0 ("left") exactly when it
    moves to +y (the driver's left in the normalised frame), on either carriageway."""
    got = scene["got"]
    keys = got.track_keys()
    lane = got["lane"].astype(np.int64)
    idx = np.flatnonzero((keys[1:] == keys[:-1]) & (lane[1:] != lane[:-1])) + 1
    k = 15  # 1.5 s either side of the line crossing
    ok = (idx - k >= 0) & (idx + k < len(got))
    idx = idx[ok]
    idx = idx[(keys[idx - k] == keys[idx]) & (keys[idx + k] == keys[idx])]
    side = (lane[idx] - lane[idx - 1]) * got["lane_sign"][idx]  # > 0 right, < 0 left
    dy = got["y"][idx + k] - got["y"][idx - k]
    for d in (1, 2):
        m = got["direction"][idx] == d
        assert (m & (side < 0)).sum() >= 3 and (m & (side > 0)).sum() >= 3, d
        assert (np.sign(dy[m]) == -np.sign(side[m])).all(), d


# --------------------------------------------------------------------------- windows


def _directions(table, w):
    """{agent id: carriageway} of the scene, and the carriageway of each window's target."""
    direction = dict(zip(table["agent"].tolist(), table["direction"].tolist(), strict=True))
    return direction, np.array([direction[int(a)] for a in w["agent_id"]])


@pytest.mark.sumo
@pytest.mark.slow
@pytest.mark.parametrize("source", ["got", "sim"])
def test_window_labels_agree_with_geometry_in_both_directions(scene, windows, source):
    w = windows[source]
    _, wd = _directions(scene[source], w)
    lat = np.array(LATERAL)[w["lat"]]
    step = 12  # 2.6 s ahead, inside the +-4 s label span
    full = w["fut_valid"][:, step]
    dx = w["fut"][:, step, 0]  # +x = the target's right
    for d in (1, 2):
        m = (wd == d) & full
        assert ((lat == "left") & m).sum() > 20 and ((lat == "right") & m).sum() > 20, d
        assert np.median(dx[(lat == "left") & m]) < -0.5, d
        assert np.median(dx[(lat == "right") & m]) > 0.5, d
        assert abs(np.median(dx[(lat == "keep") & m])) < 0.3, d
        # Of the windows that have moved sideways by then, most "left" ones moved left and
        # "right" ones right (a label also counts a change in the 4 s before t0).
        moved = m & (np.abs(dx) > 0.1)
        assert (dx[(lat == "left") & moved] < 0).mean() > 0.9, d
        assert (dx[(lat == "right") & moved] > 0).mean() > 0.75, d


@pytest.mark.sumo
@pytest.mark.slow
@pytest.mark.parametrize("source", ["got", "sim"])
def test_no_window_has_a_neighbour_from_the_other_carriageway(scene, windows, source):
    w = windows[source]
    direction, wd = _directions(scene[source], w)
    nb = w["neighbour_id"]
    has = nb >= 0
    nd = np.array([direction.get(int(a), 0) for a in nb.ravel()]).reshape(nb.shape)
    assert has.sum() > 1000
    assert (nd[has] == np.broadcast_to(wd[:, None], nb.shape)[has]).all()
    assert len(np.unique(wd)) == 2


# --------------------------------------------------------------------------- options


@pytest.mark.sumo
@pytest.mark.slow
def test_cli_opposite_carriageway_of_its_own(tmp_path):
    out = tmp_path / "h"
    assert S.main(["highway", "--minutes", "0.5", "--seed", "1", "--out", str(out),
                   "--warmup", "60", "--opposite-lanes", "2", "--opposite-no-ramp",
                   "--opposite-flow-per-lane", "700", "--no-progress"]) == 0
    rec = pd.read_csv(out / "01_recordingMeta.csv")
    upper = [float(v) for v in rec["upperLaneMarkings"][0].split(";")]
    lower = [float(v) for v in rec["lowerLaneMarkings"][0].split(";")]
    assert upper == [8.5, 12.0, 15.5] and len(lower) == 5  # 2 lanes | 3 + acceleration
    tracks = pd.read_csv(out / "01_tracks.csv")
    meta = pd.read_csv(out / "01_tracksMeta.csv").set_index("id")
    d = meta.loc[tracks["id"], "drivingDirection"].to_numpy()
    assert set(tracks["laneId"][d == 1]) <= {2, 3}  # 1 above, 2 3 lanes, 4 the median
    assert set(tracks["laneId"][d == 2]) <= {5, 6, 7, 8} and 8 in set(tracks["laneId"][d == 2])
    info = json.loads((out / "simulation.json").read_text())
    p = info["params"]
    assert p["layout"]["opposite_lanes"] == 2 and p["layout"]["opposite_on_ramp"] is False
    assert p["opposite_demand"]["flow_per_lane"] == 700.0
    assert p["demand"]["flow_per_lane"] == sc.HighwayDemand().flow_per_lane
    got = read_highd(out / "01_tracks.csv")
    assert set(np.unique(got["lane_sign"][got["direction"] == 1])) == {-1}
    assert got.meta["lane_markings"][1]["upper"] == upper


@pytest.mark.sumo
@pytest.mark.slow
def test_cli_one_direction(tmp_path):
    out = tmp_path / "h"
    assert S.main(["highway", "--minutes", "0.3", "--seed", "1", "--out", str(out),
                   "--warmup", "40", "--one-direction", "--no-progress"]) == 0
    meta = pd.read_csv(out / "01_tracksMeta.csv")
    assert set(meta["drivingDirection"]) == {2}
    info = json.loads((out / "simulation.json").read_text())
    assert info["params"]["both_directions"] is False and info["params"]["opposite_demand"] is None
    routes = (out / "sumo" / "highway.rou.xml").read_text()
    assert "d1_" not in routes and "d1_" not in (out / "sumo" / "highway.edg.xml").read_text()


# --------------------------------------------------------------------------- no SUMO


def test_layout_carriageways():
    layout = sc.HighwayLayout(opposite_lanes=2, opposite_on_ramp=False)
    assert layout.directions == (2, 1)
    one = layout.carriageway(1)
    assert (one.lanes, one.on_ramp, one.both_directions) == (2, False, False)
    assert layout.carriageway(2).lanes == 3 and layout.carriageway(2).on_ramp
    with pytest.raises(ValueError, match="drivingDirection 1"):
        sc.HighwayLayout(both_directions=False).carriageway(1)
    # direction 1's local frame: turned 180 degrees about (section centre, median / 2).
    x, y, h = layout.to_local(1, np.array([1020.0, 600.0]), np.array([6.25, 4.5]),
                              np.array([np.pi, -np.pi]))
    assert np.allclose(x, [600.0, 1020.0]) and np.allclose(y, [-1.75, 0.0])
    assert np.allclose(h, 0.0)
    assert np.allclose(layout.to_local(1, *layout.to_local(1, 700.0, 9.0)), (700.0, 9.0))
    assert list(layout.direction_of([-3.0, 1.0, 3.0, 10.0])) == [2, 2, 1, 1]
    img = S.highd_image(layout)
    assert img.upper == [8.5, 12.0, 15.5] and img.lower == [20.0, 23.5, 27.0, 30.5, 34.0]
    assert img.first_lower == 5
    assert S.carriageway_lane_ids(layout, 1) == [2, 3]
    assert S.carriageway_lane_ids(layout, 2) == [8, 7, 6, 5]  # acceleration lane first


def _two_direction_table() -> TrackTable:
    """Four vehicles in the reader's frame: upper lines 8.5 12 15.5 (laneIds 2, 3),
    median 4, lower 20 23.5 27 (laneIds 5, 6). A (direction 1) changes from lane 2 to 3,
    to its left; B ahead of it in lane 3; C (direction 2) in lane 5, D ahead in lane 6."""
    rows = []
    n = 20
    for f in range(1, n + 1):
        s = (f - 1) / (n - 1)
        # direction 1: world x = -image x, world y = image y (+y its left).
        ya = 10.25 + 3.5 * s
        rows.append(dict(agent=1, frame=f, x=-400.0 + 2.0 * f, y=ya, lane=2 if ya < 12.0 else 3,
                         lane_sign=-1, direction=1, speed=float(np.hypot(20.0, 3.5 / 1.9)),
                         heading=float(np.arctan2(3.5 / 1.9, 20.0))))
        rows.append(dict(agent=2, frame=f, x=-360.0 + 2.0 * f, y=13.75, lane=3, lane_sign=-1,
                         direction=1, speed=20.0, heading=0.0))
        # direction 2: world x = image x, world y = -image y.
        rows.append(dict(agent=3, frame=f, x=50.0 + 2.0 * f, y=-21.75, lane=5, lane_sign=1,
                         direction=2, speed=20.0, heading=0.0))
        rows.append(dict(agent=4, frame=f, x=60.0 + 2.0 * f, y=-25.25, lane=6, lane_sign=1,
                         direction=2, speed=20.0, heading=0.0))
    cols = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    m = len(rows)
    cols.update(recording=np.ones(m, np.int32), t=cols["frame"] / 10.0, accel=np.zeros(m),
                agent_type=np.full(m, int(AgentType.CAR)), length=np.full(m, 4.5),
                width=np.full(m, 1.8))
    meta = {"frame_rate": 10.0, "section_length_m": 420.0,
            "lane_markings": {1: {"upper": [8.5, 12.0, 15.5], "lower": [-27.0, -23.5, -20.0]}}}
    return TrackTable(cols, meta).sorted()


def test_highd_writer_two_directions_round_trip(tmp_path):
    table = _two_direction_table()
    dfs = W.highd_tables(table, 1)
    tr, meta = dfs["tracks"], dfs["tracksMeta"].set_index("id")
    assert meta["drivingDirection"].to_dict() == {1: 1, 2: 1, 3: 2, 4: 2}
    first = tr[tr["frame"] == 1].set_index("id")
    last = tr[tr["frame"] == 20].set_index("id")
    # Direction 1: image x = -world x, travelling -x; its left is down the image.
    assert np.isclose(first.loc[1, "x"], 398.0 - 2.25) and first.loc[1, "xVelocity"] < 0
    assert first.loc[1, "yVelocity"] > 0 and meta.loc[1, "meanXVelocity"] < 0
    assert first.loc[1, "laneId"] == 2 and last.loc[1, "laneId"] == 3
    assert meta.loc[1, "numLaneChanges"] == 1
    # B is ahead (smaller image x) in the lane to A's left, then right ahead of it.
    assert first.loc[1, "leftPrecedingId"] == 2 and first.loc[1, "precedingId"] == 0
    assert last.loc[1, "precedingId"] == 2 and last.loc[2, "followingId"] == 1
    assert first.loc[2, "rightFollowingId"] == 1
    # The gap runs from A's front bumper (its box's left edge) back to B's rear bumper.
    gap = last.loc[1, "x"] - (last.loc[2, "x"] + last.loc[2, "width"])
    assert np.isclose(gap, 40.0 - 4.5) and np.isclose(last.loc[1, "dhw"], gap)
    assert np.isclose(last.loc[1, "frontSightDistance"], last.loc[1, "x"])
    # Direction 2: as always; D is ahead in C's right lane; nobody crosses carriageways.
    assert first.loc[3, "xVelocity"] > 0 and first.loc[3, "rightPrecedingId"] == 4
    assert first.loc[3, "leftPrecedingId"] == 0 and first.loc[4, "leftFollowingId"] == 3
    # Written and read back: the same table.
    W.write_highd(table, tmp_path)
    got = read_highd(tmp_path / "01_tracks.csv")
    assert (got["agent"] == table["agent"]).all() and (got["frame"] == table["frame"]).all()
    for c in ("x", "y"):
        assert np.abs(got[c] - table[c]).max() < 0.006, c
    for c in ("lane", "lane_sign", "direction"):
        assert (got[c] == table[c]).all(), c
    assert np.abs(got["speed"] - table["speed"]).max() < 0.006
    dh = (got["heading"] - table["heading"] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(dh).max() < 0.01
    assert got.meta["lane_markings"][1] == table.meta["lane_markings"][1]


def test_highd_writer_one_list_of_markings_refuses_direction_1():
    table = _two_direction_table()
    table.meta["lane_markings"] = {1: [0.0, -3.5, -7.0]}
    with pytest.raises(ValueError, match="drivingDirection 1"):
        W.highd_tables(table, 1)
