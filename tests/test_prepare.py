"""prepare: every source kind through one path, bad input, atomic output, no-op reruns."""

from __future__ import annotations

import numpy as np
import pytest

from cotdrive_jax.data import prepare as prepare_mod
from cotdrive_jax.data import store
from cotdrive_jax.data.tasks import get_task, window_schema
from cotdrive_jax.data.tracks import AgentType, TrackError
from tests import fixtures as F


def _ngsim_long(tmp_path, *, bad_row=None):
    # 20 s tracks at 10 Hz so full 3 s histories and 5 s futures exist.
    vs = [F.ngsim_vehicle(1, [2, 3], n=200), F.ngsim_vehicle(2, [1], n=200, y0=150.0),
          F.ngsim_vehicle(3, [3], n=200, y0=60.0, speed=45.0)]
    path = F.write_ngsim_txt(tmp_path / "trajectories-0750am-0805am.txt", vs)
    if bad_row is not None:
        F.replace_field(path, bad_row, 4, "nan", sep=" ")
    return path


def test_ngsim_to_windows_via_cli(tmp_path, capsys):
    src = _ngsim_long(tmp_path)
    out = tmp_path / "prepared"
    prepare_mod.main(["--source", "ngsim", "--path", str(src), "--task", "highway",
                      "--out", str(out), "--no-tfds", "--max-neighbours", "4"])
    meta = store.load_meta(out)
    assert meta["task"]["max_neighbours"] == 4 and meta["frame_rate"] == 10.0
    total = sum(meta["counts"].values())
    assert total == 3 * (100 - 15 - 1)  # 5 Hz: 100 steps, full history, >= 1 future step
    assert "windows" in capsys.readouterr().out
    w = store.load_split(out, "train")
    assert w["hist"].shape[1:] == window_schema(get_task("highway", max_neighbours=4))[
        "hist"][0]
    # NGSIM lane 2 -> 3 is a move to the right.
    lat_of_1 = np.concatenate([store.load_split(out, s)["lat"][
        store.load_split(out, s)["agent_id"] == 1] for s in ("train", "val", "test")])
    assert (lat_of_1 == 2).any() and not (lat_of_1 == 1).any()


def test_bad_row_stops_or_is_skipped_and_reported(tmp_path):
    src = _ngsim_long(tmp_path, bad_row=7)
    with pytest.raises(TrackError) as err:
        prepare_mod.prepare(source="ngsim", path=src, task="highway", out=tmp_path / "a",
                            build_tfds=False)
    assert src.name in str(err.value) and "row 7" in str(err.value)
    assert not (tmp_path / "a").exists()
    meta = prepare_mod.prepare(source="ngsim", path=src, task="highway", out=tmp_path / "b",
                               build_tfds=False, skip_bad_tracks=True)
    assert meta["skipped_tracks"] == 1 and meta["num_tracks"] == 2


def test_urban_apolloscape_from_sumo(tmp_path):
    from cotdrive_jax.data import simulate

    scenes = tmp_path / "urban"
    simulate.run_urban(scenes, 1.0, seed=1, progress=False)
    out = tmp_path / "prepared"
    meta = prepare_mod.prepare(source="apolloscape", path=scenes, task="urban", out=out)
    assert meta["frame_rate"] == 2.0 and sum(meta["counts"].values()) > 50
    w = np.concatenate([store.load_split(out, s)["agent_type"][:, 0]
                        for s in ("train", "val", "test")])
    assert {int(AgentType.CAR), int(AgentType.PEDESTRIAN)} <= set(w.tolist())
    assert (out / "tfds" / "dataset_info.json").exists()


def test_crash_keeps_previous_output_and_rerun_is_noop(tmp_path, monkeypatch):
    src = _ngsim_long(tmp_path)
    out = tmp_path / "prepared"
    first = prepare_mod.prepare(source="ngsim", path=src, task="highway", out=out,
                                build_tfds=False)
    stamp = (out / "meta.json").stat().st_mtime_ns
    assert prepare_mod.prepare(source="ngsim", path=src, task="highway", out=out,
                               build_tfds=False) == first
    assert (out / "meta.json").stat().st_mtime_ns == stamp

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr("cotdrive_jax.data.tfds_builders.build_tfds", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        prepare_mod.prepare(source="ngsim", path=src, task="highway", out=out, seed=5)
    # The earlier complete output is untouched and no temp directory is left behind.
    assert store.load_meta(out)["seed"] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["prepared", src.name]


def test_no_windows_is_a_clear_error(tmp_path):
    src = F.write_ngsim_txt(tmp_path / "short.txt")  # 6 s tracks: too short at 3 + 5 s?
    with pytest.raises(ValueError, match="no windows"):
        prepare_mod.prepare(source="ngsim", path=src, task="highway", out=tmp_path / "o",
                            build_tfds=False, task_overrides={"min_fut_steps": 25})


def test_cli_bad_input_exits_2_with_the_file_named(tmp_path, capsys):
    src = _ngsim_long(tmp_path, bad_row=9)
    with pytest.raises(SystemExit) as e:
        prepare_mod.main(["--source", "ngsim", "--path", str(src), "--out",
                          str(tmp_path / "o"), "--no-tfds"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert src.name in err and "row 9" in err and "Traceback" not in err


def _two_recordings(tmp_path):
    vs = [F.ngsim_vehicle(1, [2, 3], n=200), F.ngsim_vehicle(2, [1], n=200, y0=150.0)]
    a = F.write_ngsim_txt(tmp_path / "src" / "trajectories-a.txt", vs)
    F.write_ngsim_txt(tmp_path / "src" / "trajectories-b.txt",
                      [F.ngsim_vehicle(7, [3], n=200, y0=60.0)] + vs[:1])
    return a.parent


def test_chunks_and_shards_hold_the_same_windows(tmp_path):
    src = _two_recordings(tmp_path)
    # By agent: both recordings have train windows, so the train split spans chunks.
    whole = prepare_mod.prepare(source="ngsim", path=src, task="highway",
                                out=tmp_path / "whole", split_by="agent")
    small = prepare_mod.prepare(source="ngsim", path=src, task="highway", split_by="agent",
                                out=tmp_path / "small", chunk_rows=50, shard_windows=40)
    assert small["counts"] == whole["counts"] and small["labels"] == whole["labels"]
    assert sorted(p.name for p in (tmp_path / "whole" / "windows").iterdir()) == [
        "test", "train", "val"]
    assert sorted(p.name for p in (tmp_path / "whole" / "windows" / "train").iterdir()
                  if p.suffix == ".npy")[:3] == ["agent_id.npy", "agent_size.npy",
                                                 "agent_type.npy"]
    shards = list((tmp_path / "small" / "tfds").glob("*-train.array_record-*"))
    assert len(shards) == -(-small["counts"]["train"] // 40) > 1  # many tiny shards
    from cotdrive_jax.data.tfds_builders import load_tfds_source

    for split in ("train", "val", "test"):
        a = store.load_split(tmp_path / "whole", split)
        b = store.load_split(tmp_path / "small", split)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        src_b = load_tfds_source(tmp_path / "small" / "tfds", split)
        if len(a["lat"]):
            np.testing.assert_array_equal(src_b[len(a["lat"]) - 1]["hist"], a["hist"][-1])


def test_rewritten_inputs_are_not_served_stale(tmp_path):
    src = _two_recordings(tmp_path)
    out = tmp_path / "o"
    first = prepare_mod.prepare(source="ngsim", path=src, task="highway", out=out,
                                build_tfds=False)
    F.write_ngsim_txt(src / "trajectories-c.txt", [F.ngsim_vehicle(9, [2], n=200)])
    second = prepare_mod.prepare(source="ngsim", path=src, task="highway", out=out,
                                 build_tfds=False)
    assert second["num_tracks"] == first["num_tracks"] + 1


def test_out_never_replaces_foreign_files_or_the_input(tmp_path):
    src = _ngsim_long(tmp_path)
    mine = tmp_path / "my_notes"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="did not write"):
        prepare_mod.prepare(source="ngsim", path=src, task="highway", out=mine,
                            build_tfds=False)
    assert (mine / "notes.txt").read_text() == "keep me"
    with pytest.raises(ValueError, match="would replace the input"):
        prepare_mod.prepare(source="ngsim", path=src, task="highway", out=tmp_path,
                            build_tfds=False)
    assert src.exists()
    # Our own earlier output is replaced without fuss.
    out = tmp_path / "o"
    prepare_mod.prepare(source="ngsim", path=src, task="highway", out=out, build_tfds=False)
    prepare_mod.prepare(source="ngsim", path=src, task="highway", out=out, build_tfds=False,
                        seed=4)
    assert store.load_meta(out)["seed"] == 4


def test_reader_options_reach_the_reader(tmp_path):
    src = _ngsim_long(tmp_path)
    centre = tmp_path / "c"
    front = tmp_path / "f"
    prepare_mod.main(["--source", "ngsim", "--path", str(src), "--out", str(centre),
                      "--no-tfds"])
    prepare_mod.main(["--source", "ngsim", "--path", str(src), "--out", str(front),
                      "--no-tfds", "--option", "reference=front"])
    a, b = (store.load_split(d, "train") for d in (centre, front))
    # Same target-frame histories (a shift of the whole track), different world origin.
    assert not np.allclose(a["origin"][:, 0], b["origin"][:, 0])
    np.testing.assert_allclose(a["hist"][:, 0], b["hist"][:, 0], atol=1e-4)
    with pytest.raises(SystemExit):
        prepare_mod.main(["--source", "ngsim", "--path", str(src), "--out", str(front),
                          "--option", "no-equals-sign"])
