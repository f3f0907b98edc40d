"""CS-LSTM .mat export and import: round trip, preprocess_data.m labels and grid."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scipy.io as sio

from cotdrive_jax.data import validate as V
from cotdrive_jax.data.readers import cslstm_mat as C
from cotdrive_jax.data.readers import cslstm_read, read_highd, read_ngsim
from cotdrive_jax.data.resample import resample
from cotdrive_jax.data.splits import assign_splits
from cotdrive_jax.data.tasks import SPLITS
from cotdrive_jax.data.tracks import TrackError, TrackTable, from_partial
from tests import fixtures as F
from tests.track_builders import synthetic_table

FT = 0.3048


def _matlab_round(v: float) -> float:
    return math.copysign(math.floor(abs(v) + 0.5), v)


def reference_preprocess(rows: np.ndarray) -> np.ndarray:
    """Loop-by-loop port of preprocess_data.m's parse step (rows in traj order)."""
    out = np.zeros((len(rows), 47))
    out[:, :6] = rows
    for k in range(len(rows)):
        ds, veh, t, lane = rows[k, 0], rows[k, 1], rows[k, 2], rows[k, 5]
        vt = rows[(rows[:, 0] == ds) & (rows[:, 1] == veh)]
        ind = int(np.flatnonzero(vt[:, 2] == t)[0])
        ub, lb = min(len(vt) - 1, ind + 40), max(0, ind - 40)
        if vt[ub, 5] > vt[ind, 5] or vt[ind, 5] > vt[lb, 5]:
            out[k, 6] = 3
        elif vt[ub, 5] < vt[ind, 5] or vt[ind, 5] < vt[lb, 5]:
            out[k, 6] = 2
        else:
            out[k, 6] = 1
        ub, lb = min(len(vt) - 1, ind + 50), max(0, ind - 30)
        if ub == ind or lb == ind:
            out[k, 7] = 1
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                v_hist = np.float64(vt[ind, 4] - vt[lb, 4]) / (ind - lb)
                v_fut = np.float64(vt[ub, 4] - vt[ind, 4]) / (ub - ind)
                out[k, 7] = 2 if v_fut / v_hist < 0.8 else 1
        fr = rows[(rows[:, 0] == ds) & (rows[:, 2] == t)]
        for base, off in ((1, -1), (14, 0), (27, 1)):
            for r in fr[fr[:, 5] == lane + off]:
                y = r[4] - rows[k, 4]
                if abs(y) < 90 and (off != 0 or y != 0):
                    out[k, 7 + base + int(_matlab_round((y + 90) / 15))] = r[1]
    return out


def _load_all(out_dir):
    return {name: sio.loadmat(str(out_dir / f)) for name, f in C.SPLIT_FILES.items()}


def test_round_trip_at_10hz(tmp_path):
    table = synthetic_table()
    C.export_cslstm_mat(table, tmp_path / "mat", seed=3)
    back = C.read_cslstm_mat(tmp_path / "mat")
    assert len(back) == len(table) and back.frame_rate == 10.0
    for k in ("recording", "agent", "frame"):
        np.testing.assert_array_equal(back[k], table[k])
    np.testing.assert_allclose(back["x"], table["x"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(back["y"], table["y"], rtol=0, atol=1e-9)
    known = back["lane_sign"] != 0
    assert known.mean() > 0.5
    np.testing.assert_array_equal(back["lane"][known], table["lane"][known])
    # The published split is the seeded assign_splits by vehicle, kept in the `split`
    # column from the file each track came from (index into tasks.SPLITS).
    want = assign_splits(table["recording"], table["agent"], seed=3)
    assert set(want.tolist()) == {0, 1, 2}
    assert back["split"].dtype == np.int8
    np.testing.assert_array_equal(back["split"], want)
    assert list(back.meta["cslstm_samples"]) == list(SPLITS)
    # The samples of each file belong to that file's split.
    for i, name in enumerate(SPLITS):
        s = back.meta["cslstm_samples"][name]
        rows = np.isin(back.track_keys(), V.track_key(s["recording"], s["agent"]))
        assert rows.any() and (back["split"][rows] == i).all()
    # Without the id map the split still comes from the files; direction has no source.
    raw = C.read_cslstm_mat(tmp_path / "mat", use_id_map=False)
    np.testing.assert_array_equal(raw["split"], want)
    assert (raw["direction"] == 0).all()


def test_labels_grid_and_filter_match_preprocess_data_m(tmp_path):
    table = synthetic_table()
    C.export_cslstm_mat(table, tmp_path / "mat", seed=0)
    mats = _load_all(tmp_path / "mat")
    lx, ly = -table["y"] / FT, table["x"] / FT
    rows = np.c_[table["recording"], table["agent"], table["frame"], lx, ly, table["lane"]]
    ref = reference_preprocess(rows)
    ref_index = {tuple(r[:3].astype(int)): i for i, r in enumerate(ref)}
    seen_lat, seen_lon, n_rows = set(), set(), 0
    for m in mats.values():
        traj, tracks = m["traj"], m["tracks"]
        for row in traj:
            r = ref[ref_index[tuple(row[:3].astype(int))]]
            np.testing.assert_allclose(row[3:6], r[3:6], atol=1e-9)
            np.testing.assert_array_equal(row[6:], r[6:])
            seen_lat.add(row[6])
            seen_lon.add(row[7])
            # Filter: the 31st frame of the track <= t and the last frame > t + 1.
            trk = tracks[int(row[0]) - 1][int(row[1]) - 1]
            assert trk[0, 30] <= row[2] and trk[0, -1] > row[2] + 1
        n_rows += len(traj)
    assert seen_lat == {1, 2, 3} and seen_lon == {1, 2}
    # Every row that satisfies the filter is exported.
    keys = table.track_keys()
    want = 0
    for k in np.unique(keys):
        f = table["frame"][keys == k]
        want += int(np.sum((len(f) > 30) & (f[min(30, len(f) - 1)] <= f) & (f[-1] > f + 1)))
    assert n_rows == want
    assert np.count_nonzero(np.concatenate([m["traj"][:, 8:] for m in mats.values()])) > 0


def test_files_load_like_ngsim_dataset(tmp_path):
    """Index the files the way conv-social-pooling's utils.ngsimDataset does."""
    C.export_cslstm_mat(synthetic_table(), tmp_path / "mat", seed=1)
    for m in _load_all(tmp_path / "mat").values():
        d, t = m["traj"], m["tracks"]
        assert d.shape[1] == 47
        for idx in range(0, len(d), 37):
            ds, veh, fr = int(d[idx, 0]), int(d[idx, 1]), d[idx, 2]
            ref = t[ds - 1][veh - 1].transpose()
            pos = ref[np.where(ref[:, 0] == fr)][0, 1:3]
            np.testing.assert_allclose(pos, d[idx, 3:5])
            start = np.argwhere(ref[:, 0] == fr).item()
            assert len(ref[max(0, start - 30):start + 1:2]) == 16  # full 3 s history
            for nb in d[idx, 8:].astype(int):
                if nb == 0 or t.shape[1] <= nb - 1:
                    continue
                assert t[ds - 1][nb - 1].size == 0 or t[ds - 1][nb - 1].shape[0] == 3


def test_highd_25hz_is_resampled_and_direction_1_lanes_mirrored(tmp_path):
    n = 250  # 10 s at 25 Hz
    vehicles = [F.highd_vehicle(1, 1, [2, 3], n=n, x0=390.0),
                F.highd_vehicle(2, 2, [5, 6], n=n, x0=10.0),
                F.highd_vehicle(3, 1, [3], n=n, x0=380.0)]
    table = read_highd(F.write_highd(tmp_path / "h", vehicles=vehicles))
    C.export_cslstm_mat(table, tmp_path / "mat", seed=0)
    back = C.read_cslstm_mat(tmp_path / "mat")
    assert back.frame_rate == 10.0
    for a in (1, 2):
        src = table.take(table["agent"] == a)
        got = back.take(back["agent"] == a)
        assert len(got) == 100  # t = 0.04 .. 10.0 s on the 10 Hz grid
        np.testing.assert_allclose(got["x"], np.interp(got["t"], src["t"], src["x"]),
                                   atol=1e-9)
        np.testing.assert_allclose(got["y"], np.interp(got["t"], src["t"], src["y"]),
                                   atol=1e-9)
        known = got["lane_sign"] != 0
        assert set(got["lane"][known].tolist()) <= set(src["lane"].tolist())
        assert set(got["lane_sign"][known].tolist()) == set(src["lane_sign"].tolist())
    ids = json.loads((tmp_path / "mat" / C.ID_MAP).read_text())
    assert ids["source_frame_rate"] == 25.0
    # Exported lanes grow to the right: direction 1 (lane 2 -> 3 = LEFT) gets label 2.
    samples = C.read_cslstm_mat(tmp_path / "mat", use_id_map=False)
    labels = {}
    for s in samples.meta["cslstm_samples"].values():
        for a, lat in zip(s["agent"], s["lat"], strict=True):
            labels.setdefault(int(a), set()).add(int(lat))
    assert labels[1] == {1, 2}  # left only
    assert labels[2] == {1, 3}  # right only
    assert labels[3] == {1}


def test_highd_directions_survive_the_round_trip(tmp_path):
    n = 250
    vehicles = [F.highd_vehicle(1, 1, [2, 3], n=n, x0=390.0),
                F.highd_vehicle(2, 2, [5, 6], n=n, x0=10.0),
                F.highd_vehicle(3, 1, [3], n=n, x0=380.0),
                F.highd_vehicle(4, 2, [6], n=n, x0=30.0)]
    table = read_highd(F.write_highd(tmp_path / "h", vehicles=vehicles))
    assert set(np.unique(table["direction"]).tolist()) == {1, 2}
    C.export_cslstm_mat(table, tmp_path / "mat", seed=0)
    ids = json.loads((tmp_path / "mat" / C.ID_MAP).read_text())
    assert sorted(zip(ids["vehicles"]["agent"], ids["vehicles"]["direction"],
                      strict=True)) == [(1, 1), (2, 2), (3, 1), (4, 2)]
    back = C.read_cslstm_mat(tmp_path / "mat")
    want = {1: 1, 2: 2, 3: 1, 4: 2}
    got = {int(a): set(back["direction"][back["agent"] == a].tolist()) for a in want}
    assert got == {a: {d} for a, d in want.items()}  # two direction groups again
    assert back["direction"].dtype == np.int8
    # A map written before direction was kept: one group, as before.
    del ids["vehicles"]["direction"]
    (tmp_path / "mat" / C.ID_MAP).write_text(json.dumps(ids))
    assert (C.read_cslstm_mat(tmp_path / "mat")["direction"] == 0).all()


def test_export_resamples_with_the_task_resampler(tmp_path):
    """The exported 10 Hz points are resample.resample's, lanes from the earlier sample."""
    # 12.5 Hz: 10 Hz point k lies at source frame 1.25 k, so the point at t = 3.9 s
    # (frame 48.75) is nearer to frame 49, where vehicle 1 enters lane 3.
    n = 100
    f = np.arange(n)
    c = {"recording": np.ones(2 * n, np.int64), "agent": np.repeat([1, 2], n),
         "frame": np.r_[f, f], "x": np.r_[30.0 * f / 12.5, 20.0 + 25.0 * f / 12.5],
         "y": np.r_[np.full(n, -5.0), np.full(n, -1.5)],
         "lane": np.r_[np.where(f < 49, 2, 3), np.full(n, 1)],
         "lane_sign": np.ones(2 * n, np.int8)}
    table = from_partial(c, {"source": "synthetic", "frame_rate": 12.5})
    C.export_cslstm_mat(table, tmp_path / "mat", seed=0)
    back = C.read_cslstm_mat(tmp_path / "mat")
    r = resample(table, 10.0)
    np.testing.assert_array_equal(back["agent"], r["agent"])
    np.testing.assert_array_equal(back["frame"], r["step"])
    np.testing.assert_allclose(back["x"], r["x"], atol=1e-9)
    np.testing.assert_allclose(back["y"], r["y"], atol=1e-9)
    known = back["lane_sign"] != 0
    np.testing.assert_array_equal(back["lane"][known], r["lane"][known])
    v1 = (back["agent"] == 1) & known
    lane_at = dict(zip(back["frame"][v1].tolist(), back["lane"][v1].tolist(), strict=True))
    assert lane_at[39] == 2 and lane_at[40] == 3  # earlier sample: 48 at 3.9 s, 50 at 4.0 s


def test_slow_tables_are_refused(tmp_path):
    t = synthetic_table()
    t.meta["frame_rate"] = 5.0
    with pytest.raises(ValueError, match="5 Hz"):
        C.export_cslstm_mat(t, tmp_path / "mat", seed=0)


def test_large_ids_are_remapped_and_restored(tmp_path):
    table = synthetic_table(agent_offset=1_000_000, recording=5000)
    C.export_cslstm_mat(table, tmp_path / "mat", seed=0)
    traj = sio.loadmat(str(tmp_path / "mat" / "TrainSet.mat"))["traj"]
    assert traj[:, 0].max() == 1 and traj[:, 1].max() <= 14
    ids = json.loads((tmp_path / "mat" / C.ID_MAP).read_text())
    assert set(ids["vehicles"]["agent"]) == set(range(1_000_001, 1_000_015))
    back = C.read_cslstm_mat(tmp_path / "mat")
    np.testing.assert_array_equal(back["agent"], table["agent"])
    assert set(np.unique(back["recording"]).tolist()) == {5000}
    raw = C.read_cslstm_mat(tmp_path / "mat", use_id_map=False)
    assert set(np.unique(raw["recording"]).tolist()) == {1}


def test_id_threshold_split_is_preprocess_data_m(tmp_path):
    C.export_cslstm_mat(synthetic_table(), tmp_path / "mat", seed=0, split="id_threshold")
    mats = _load_all(tmp_path / "mat")
    # max id 14: round(9.8) = 10 train, round(11.2) = 11 val, rest test.
    assert set(mats["train"]["traj"][:, 1].astype(int)) <= set(range(1, 11))
    assert set(mats["val"]["traj"][:, 1].astype(int)) <= {11}
    assert set(mats["test"]["traj"][:, 1].astype(int)) <= {12, 13, 14}


def test_import_of_a_published_style_single_precision_file(tmp_path):
    """Hand-made file in the .m layout (single, no id map): ids and feet as stored."""
    frames = np.arange(1, 41, dtype=np.float32)
    trk = np.vstack([frames, np.full(40, 18.0, np.float32), 100 + 5 * frames])
    tracks = np.empty((2, 3), object)
    for i in range(tracks.size):
        tracks.flat[i] = np.zeros((0, 0))
    tracks[1, 2] = trk  # dataset 2, vehicle 3
    traj = np.zeros((5, 47), np.float32)
    traj[:, 0], traj[:, 1], traj[:, 2] = 2, 3, frames[31:36]
    traj[:, 3], traj[:, 4], traj[:, 5] = 18.0, 100 + 5 * frames[31:36], 2
    traj[:, 6], traj[:, 7] = [1, 2, 3, 3, 1], 1
    sio.savemat(str(tmp_path / "TestSet.mat"), {"traj": traj, "tracks": tracks})
    t = C.read_cslstm_mat(tmp_path / "TestSet.mat")
    # The file's lateral labels (1 keep, 2 left, 3 right) as LATERAL indices, -1 where
    # the row is only in `tracks`.
    assert t["lat_label"].dtype == np.int8
    np.testing.assert_array_equal(t["lat_label"][31:36], [0, 1, 2, 2, 0])
    assert (np.delete(t["lat_label"], np.s_[31:36]) == -1).all()
    assert len(t) == 40 and set(t["recording"].tolist()) == {2}
    assert set(t["agent"].tolist()) == {3}
    np.testing.assert_allclose(t["x"], (100 + 5 * frames) * FT, rtol=1e-6)
    np.testing.assert_allclose(t["y"], -18.0 * FT, rtol=1e-6)
    np.testing.assert_allclose(t["speed"], 50 * FT, rtol=1e-5)
    assert np.sum(t["lane_sign"] != 0) == 5 and set(t["lane"][t["lane_sign"] != 0]) == {2}
    s = t.meta["cslstm_samples"]["test"]
    np.testing.assert_array_equal(s["frame"], frames[31:36])
    assert (t["split"] == SPLITS.index("test")).all()  # from the file name
    # A file of another name carries no published split.
    (tmp_path / "TestSet.mat").rename(tmp_path / "mine.mat")
    assert (C.read_cslstm_mat(tmp_path / "mine.mat")["split"] == -1).all()


def _one_vehicle_file(path, local_y, local_x=18.0):
    """A TestSet.mat in the .m layout with one vehicle at the given localY per frame."""
    n = len(local_y)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = np.arange(1, n + 1, dtype=np.float64)
    tracks = np.empty((1, 1), object)
    tracks[0, 0] = np.vstack([frames, np.full(n, local_x), local_y])
    traj = np.zeros((n - 35, 47))
    traj[:, 0], traj[:, 1], traj[:, 2] = 1, 1, frames[31:n - 4]
    traj[:, 3], traj[:, 4], traj[:, 5] = local_x, local_y[31:n - 4], 2
    traj[:, 6], traj[:, 7] = 1, 1
    sio.savemat(str(path), {"traj": traj, "tracks": tracks})
    return path


@pytest.mark.parametrize("ftps,hint", [(40.0 * FT, "look like metres"),
                                       (200.0, "lower rate than 10 Hz")])
def test_implausible_speeds_name_file_and_variable(tmp_path, ftps, hint):
    k = np.arange(60)
    ok = _one_vehicle_file(tmp_path / "ok" / "TestSet.mat", 100 + 4.0 * k)  # 40 ft/s
    assert C.median_speed_ftps(cslstm_read._read_one(ok, False)[0]) == (pytest.approx(40.0), 59)
    C.read_cslstm_mat(ok)
    bad = _one_vehicle_file(tmp_path / "TestSet.mat", 100 + ftps / 10 * k)
    with pytest.raises(TrackError) as e:
        C.read_cslstm_mat(bad)
    msg = str(e.value)
    assert str(bad) in msg and e.value.column == "tracks" and hint in msg
    assert f"{ftps:.3g} ft/s" in msg and "check_units=False" in msg
    t = C.read_cslstm_mat(bad, check_units=False)
    np.testing.assert_allclose(t["speed"], ftps * FT, rtol=1e-6)
    # The check also runs when the file is read as part of a directory.
    with pytest.raises(TrackError, match="implausible speeds"):
        C.read_cslstm_mat(tmp_path)


def test_cli_export(tmp_path, capsys):
    vs = [F.ngsim_vehicle(i, [1 + i % 3], n=60, y0=40.0 * i) for i in range(1, 5)]
    src = F.write_ngsim_txt(tmp_path / "t.txt", vs)
    rc = C.main(["export", "--source", "ngsim", "--path", str(src), "--out",
                 str(tmp_path / "mat"), "--seed", "7"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert sum(c["vehicles"] for c in out["counts"].values()) == 4
    back = C.read_cslstm_mat(tmp_path / "mat")
    ref = read_ngsim(src)
    np.testing.assert_allclose(back["x"], ref["x"], atol=1e-9)
    assert C.main(["export", "--source", "ngsim", "--path", str(tmp_path / "none.txt"),
                   "--out", str(tmp_path / "m2"), "--seed", "7"]) == 2


def test_out_dir_with_other_files_is_refused(tmp_path):
    (tmp_path / "mat").mkdir()
    (tmp_path / "mat" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError):
        C.export_cslstm_mat(synthetic_table(), tmp_path / "mat", seed=0)
    assert (tmp_path / "mat" / "notes.txt").exists()
    C.export_cslstm_mat(synthetic_table(), tmp_path / "mat2", seed=0)
    C.export_cslstm_mat(synthetic_table(), tmp_path / "mat2", seed=1)  # overwrite ours
    assert json.loads((tmp_path / "mat2" / C.ID_MAP).read_text())["seed"] == 1


def test_module_cli_runs(tmp_path):
    import subprocess
    import sys

    src = F.write_highd(tmp_path / "h", vehicles=[F.highd_vehicle(1, 2, [5], n=200)])
    res = subprocess.run(
        [sys.executable, "-W", "error::RuntimeWarning", "-m",
         "cotdrive_jax.data.readers.cslstm_mat", "export", "--source", "highd", "--path",
         str(src.parent), "--out", str(tmp_path / "mat"), "--seed", "0"],
        capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "mat" / "TestSet.mat").exists()


def test_reexport_keeps_the_published_split(tmp_path):
    table = synthetic_table()
    C.export_cslstm_mat(table, tmp_path / "a", seed=3)
    back = C.read_cslstm_mat(tmp_path / "a")
    # A different seed must not reshuffle a published split ("auto" keeps the table's).
    C.export_cslstm_mat(back, tmp_path / "b", seed=99)
    again = C.read_cslstm_mat(tmp_path / "b")
    np.testing.assert_array_equal(again["split"], back["split"])
    C.export_cslstm_mat(back, tmp_path / "c", seed=99, split="random")
    assert not np.array_equal(C.read_cslstm_mat(tmp_path / "c")["split"], back["split"])
    with pytest.raises(ValueError, match="published split"):
        C.export_cslstm_mat(table, tmp_path / "d", seed=0, split="table")


def _highd_two_carriageways(tmp_path) -> TrackTable:
    n = 250
    vehicles = [F.highd_vehicle(1, 1, [2, 3], n=n, x0=390.0),
                F.highd_vehicle(2, 2, [5, 6], n=n, x0=10.0),
                F.highd_vehicle(3, 1, [3], n=n, x0=380.0),
                F.highd_vehicle(4, 2, [6, 5], n=n, x0=30.0),
                F.highd_vehicle(5, 2, [5], n=n, x0=45.0),
                F.highd_vehicle(6, 1, [2], n=n, x0=375.0)]
    return read_highd(F.write_highd(tmp_path / "h", vehicles=vehicles))


def test_import_lat_label_is_the_traj_label(tmp_path):
    C.export_cslstm_mat(synthetic_table(), tmp_path / "mat", seed=3)
    back = C.read_cslstm_mat(tmp_path / "mat")
    keys = V.track_key(back["recording"], back["agent"])
    pairs = np.c_[keys, back["frame"]].astype(np.float64)
    in_traj = np.zeros(len(back), bool)
    for s in back.meta["cslstm_samples"].values():
        q = np.c_[V.track_key(s["recording"], s["agent"]), s["frame"]].astype(np.float64)
        p = cslstm_read._search_pairs(pairs, q)
        assert (p >= 0).all()
        np.testing.assert_array_equal(back["lat_label"][p], s["lat"] - 1)
        in_traj[p] = True
    assert set(back["lat_label"][in_traj].tolist()) == {0, 1, 2}
    assert (back["lat_label"][~in_traj] == -1).all() and (~in_traj).sum() > 0


@pytest.mark.parametrize("make", [lambda p: synthetic_table(), _highd_two_carriageways],
                         ids=["platoon_10hz", "highd_25hz_two_directions"])
def test_reexport_of_an_import_reproduces_traj(tmp_path, make):
    """export(import(export(table))) == export(table): laneId, labels and the grid too."""
    table = make(tmp_path)
    C.export_cslstm_mat(table, tmp_path / "a", seed=3)
    back = C.read_cslstm_mat(tmp_path / "a")
    assert (back["lane_sign"] == 0).any()  # tracks-only rows: the file has no lane
    C.export_cslstm_mat(back, tmp_path / "b", seed=3)
    a, b = _load_all(tmp_path / "a"), _load_all(tmp_path / "b")
    lats = set()
    for name in C.SPLIT_FILES:
        ta, tb = a[name]["traj"], b[name]["traj"]
        assert ta.shape == tb.shape and len(ta)
        np.testing.assert_array_equal(tb[:, :3], ta[:, :3])
        np.testing.assert_allclose(tb[:, 3:5], ta[:, 3:5], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(tb[:, 5:8], ta[:, 5:8])  # laneId, lat, lon
        np.testing.assert_array_equal(tb[:, 8:], ta[:, 8:])  # neighbour grid
        lats |= set(ta[:, 6].tolist())
    assert lats == {1, 2, 3}


def test_reexport_grid_needs_the_inferred_lanes(tmp_path):
    # Without lanes for the tracks-only rows (the first 3 s of every track) those rows
    # drop out of everybody's grid: the inference is what keeps the grid.
    C.export_cslstm_mat(synthetic_table(), tmp_path / "a", seed=3)
    back = C.read_cslstm_mat(tmp_path / "a")
    C.export_cslstm_mat(back, tmp_path / "b", seed=3, infer_lanes=False)
    a, b = _load_all(tmp_path / "a"), _load_all(tmp_path / "b")
    differ = sum(int(np.any(a[n]["traj"][:, 8:] != b[n]["traj"][:, 8:], axis=1).sum())
                 for n in C.SPLIT_FILES)
    assert differ > 0
    # Lateral labels stay published; recomputed without lanes they change near the start.
    for n in C.SPLIT_FILES:
        np.testing.assert_array_equal(b[n]["traj"][:, 6], a[n]["traj"][:, 6])
    C.export_cslstm_mat(back, tmp_path / "c", seed=3, infer_lanes=False,
                        published_labels=False)
    c = _load_all(tmp_path / "c")
    assert any(np.any(c[n]["traj"][:, 6] != a[n]["traj"][:, 6]) for n in C.SPLIT_FILES)


def test_published_lateral_labels_are_exported_as_they_are(tmp_path):
    C.export_cslstm_mat(synthetic_table(), tmp_path / "a", seed=3)
    back = C.read_cslstm_mat(tmp_path / "a")
    # Overwrite the published labels of every traj row with "left" (CS-LSTM 2).
    published = back["lat_label"] >= 0
    back["lat_label"][published] = 1
    C.export_cslstm_mat(back, tmp_path / "b", seed=3)
    for m in _load_all(tmp_path / "b").values():
        assert (m["traj"][:, 6] == 2).all()
    # published_labels=False recomputes them from the lanes (all three labels again).
    C.export_cslstm_mat(back, tmp_path / "c", seed=3, published_labels=False)
    got = np.concatenate([m["traj"][:, 6] for m in _load_all(tmp_path / "c").values()])
    assert set(got.tolist()) == {1, 2, 3}


def test_infer_lanes_from_bands():
    # Recording 1, direction 1: lanes 1 / 2 / 3 (sign +1) with centres y = -2, -5.5, -9.
    # Track 1 is known in lane 2 after its first two rows; track 2 has no known row.
    # Recording 1, direction 2 (sign -1): one band, lane 7 at y = 20.
    rec = np.ones(14, np.int64)
    direction = np.r_[np.ones(11), 2, 2, 2].astype(np.int64)
    agent = np.r_[1, 1, 1, 1, 2, 2, 3, 4, 5, 6, 7, 8, 8, 8]
    y = np.r_[-8.8, -6.0, -5.5, -5.4, -2.1, -30.0, -2.0, -5.5, -9.0, -2.0, -9.0,
              20.3, 22.5, 20.0]
    lane = np.r_[-1, -1, 2, 2, -1, -1, 1, 2, 3, 1, 3, -1, -1, 7]
    sign = np.r_[0, 0, 1, 1, 0, 0, 1, 1, 1, 1, 1, 0, 0, -1]
    keys = V.track_key(rec, agent)
    got_lane, got_sign = C.infer_lanes_from_bands(rec, direction, keys, lane, sign, y)
    # Nearest band centre (lane 3 for y = -8.8, lane 2 for -6.0); the group's only sign
    # for track 2; -30 m is far from every band and stays unknown.
    np.testing.assert_array_equal(got_lane[:6], [3, 2, 2, 2, 1, -1])
    np.testing.assert_array_equal(got_sign[:6], [1, 1, 1, 1, 1, 0])
    # Direction 2 uses its own band (never direction 1's lanes): 20.3 -> lane 7, sign -1;
    # 22.5 m is 2.5 m off a single band (within 0.75 x 3.7 m) -> lane 7 too.
    np.testing.assert_array_equal(got_lane[11:], [7, 7, 7])
    np.testing.assert_array_equal(got_sign[11:], [-1, -1, -1])
    # Known rows are untouched and the inputs are not modified.
    known = sign != 0
    np.testing.assert_array_equal(got_lane[known], lane[known])
    assert lane[0] == -1 and sign[0] == 0
