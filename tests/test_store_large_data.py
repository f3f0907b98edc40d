"""The branches a full-size dataset takes, forced at small size.

Track tables spilled to disk between prepare's two passes, many prepare chunks appended to
one split's files, many tiny ArrayRecord shards read
across their boundaries, chunked iteration, memory-mapped reading (also in a grain
worker process, which reopens the files by path), feature tables shorter than the split,
and a TFDS build in a process where TensorFlow cannot be imported.
"""

from __future__ import annotations

import importlib.util
import pickle
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from cotdrive_jax.data import pipeline, store, tfds_builders
from cotdrive_jax.data import prepare as prepare_mod
from cotdrive_jax.data.forecast_inputs import FeatureColumn, forecast_source, text_features
from tests import fixtures as F


def _recordings(tmp_path, n=4):
    src = tmp_path / "src"
    for r in range(n):
        vs = [F.ngsim_vehicle(10 * r + 1, [2, 3], n=200),
              F.ngsim_vehicle(10 * r + 2, [1], n=200, y0=150.0),
              F.ngsim_vehicle(10 * r + 3, [3], n=200, y0=60.0, speed=45.0)]
        F.write_ngsim_txt(src / f"trajectories-{r}.txt", vs)
    return src


def test_many_chunks_and_shards_give_the_windows_of_one_pass(tmp_path):
    src = _recordings(tmp_path)
    one = prepare_mod.prepare(source="ngsim", path=src, task="highway", out=tmp_path / "a",
                              split_by="agent")
    many = prepare_mod.prepare(source="ngsim", path=src, task="highway", out=tmp_path / "b",
                               split_by="agent", chunk_rows=10, shard_windows=7,
                               spill_rows=1)
    assert one["counts"] == many["counts"] and one["labels"] == many["labels"]
    assert many["spilled_tracks"] and not one["spilled_tracks"]  # tables went to disk
    for key in ("num_rows", "num_tracks", "split_plan", "leakage", "copies"):
        assert one[key] == many[key], key
    assert not (tmp_path / "b" / "_tracks").exists()  # the spill is gone
    shards = sorted((tmp_path / "b" / "tfds").glob("*-train.array_record-*"))
    assert len(shards) == -(-many["counts"]["train"] // 7) >= 5
    for split in ("train", "val", "test"):
        a = store.load_split(tmp_path / "a", split)
        b = store.load_split(tmp_path / "b", split)
        assert isinstance(b["hist"], np.memmap)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        chunks = list(store.iter_split(tmp_path / "b", split, chunk=5))
        joined = {k: np.concatenate([c[k] for c in chunks]) for k in a}
        for k in a:
            np.testing.assert_array_equal(joined[k], a[k], err_msg=k)
        if len(a["lat"]):
            src_t = tfds_builders.load_tfds_source(tmp_path / "b" / "tfds", split)
            idx = np.arange(len(a["lat"]))[::-1]  # across every shard boundary
            got = tfds_builders.BatchReader(src_t)(idx)
            for k in a:
                np.testing.assert_array_equal(got[k], a[k][idx], err_msg=k)


def test_spilled_tables_find_duplicates_and_plan_as_in_memory(tmp_path):
    src = _recordings(tmp_path, n=3)
    # A fourth file repeating the first under another name: a copy to drop.
    (src / "trajectories-9.txt").write_bytes((src / "trajectories-0.txt").read_bytes())
    kw = dict(source="ngsim", path=src, task="highway")
    mem = prepare_mod.prepare(**kw, out=tmp_path / "mem", build_tfds=False)
    disk = prepare_mod.prepare(**kw, out=tmp_path / "disk", build_tfds=False, spill_rows=1)
    assert disk["spilled_tracks"] and len(mem["duplicates"]) == 1
    for key in ("duplicates", "split_plan", "counts", "labels", "num_rows", "num_tracks"):
        assert mem[key] == disk[key], key
    for split in ("train", "val", "test"):
        a, b = store.load_split(tmp_path / "mem", split), store.load_split(tmp_path / "disk",
                                                                             split)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_the_tfds_build_needs_no_tensorflow(tmp_path):
    # The project installs no TensorFlow (TFDS's own shuffler needs it to spill); the
    # build writes its ArrayRecord shards itself. In a fresh process, so nothing else
    # imported TensorFlow first.
    if importlib.util.find_spec("tensorflow") is not None:
        pytest.skip("TensorFlow is installed here; the project never installs it")
    src = _recordings(tmp_path, n=2)
    code = textwrap.dedent(f"""
        import sys
        from cotdrive_jax.data import prepare, tfds_builders
        prepare.prepare(source="ngsim", path={str(src)!r}, task="highway",
                        out={str(tmp_path / "o")!r}, shard_windows=3)
        src = tfds_builders.load_tfds_source({str(tmp_path / "o" / "tfds")!r}, "train")
        batch = tfds_builders.BatchReader(src)(list(range(len(src))))
        assert "tensorflow" not in sys.modules
        print("ok", len(src), batch["hist"].shape)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.startswith("ok")


def test_memory_mapped_source_in_a_grain_worker(tmp_path):
    src = _recordings(tmp_path, n=2)
    prepare_mod.prepare(source="ngsim", path=src, task="highway", out=tmp_path / "o",
                        build_tfds=False, split_by="agent")
    source = pipeline.ArraySource.from_dir(tmp_path / "o", "train")
    assert isinstance(source.arrays["hist"], np.memmap)
    loader = pipeline.make_loader(source, batch_size=4, shuffle=True, seed=0, num_epochs=1,
                                  shard_index=0, shard_count=1, worker_count=1)
    in_worker = list(loader)
    local = list(pipeline.make_loader(source, batch_size=4, shuffle=True, seed=0,
                                      num_epochs=1, shard_index=0, shard_count=1))
    assert len(in_worker) == len(local) > 2
    for a, b in zip(in_worker, local, strict=True):
        np.testing.assert_array_equal(a["hist"], b["hist"])


def test_feature_column_reads_rows_on_demand(tmp_path):
    table = np.arange(12, dtype=np.float32).reshape(6, 2)
    table[2] = np.nan  # a window without an annotation
    d = tmp_path / "text" / "features" / "enc-max"
    d.mkdir(parents=True)
    np.save(d / "train.npy", table)
    feat, valid = text_features(tmp_path / "text", "train", 9)  # table shorter than split
    assert isinstance(feat, FeatureColumn) and isinstance(feat.table, np.memmap)
    assert feat.shape == (9, 2) and valid.tolist() == [True, True, False, True, True, True,
                                                       False, False, False]
    np.testing.assert_array_equal(feat[np.array([1, 2, 7])],
                                  [[2, 3], [0, 0], [0, 0]])
    np.testing.assert_array_equal(feat[3:5], table[3:5])
    whole = np.asarray(feat)
    assert whole.shape == (9, 2) and np.isfinite(whole).all() and whole[2].sum() == 0


def test_forecast_source_pickles_as_its_arguments(tmp_path):
    src = _recordings(tmp_path, n=2)
    prepare_mod.prepare(source="ngsim", path=src, task="highway", out=tmp_path / "o",
                        build_tfds=False, split_by="agent")
    fs = forecast_source(tmp_path / "o", None, "train", text_dim=8)
    blob = pickle.dumps(fs)
    assert len(blob) < 2000  # the arguments, not the arrays
    again = pickle.loads(blob)
    idx = np.array([3, 0, 5])
    for k, v in fs.gather(idx).items():
        np.testing.assert_array_equal(v, again.gather(idx)[k], err_msg=k)


def test_training_reads_without_readahead_and_the_same_windows(tmp_path, monkeypatch):
    src = _recordings(tmp_path, n=2)
    prepare_mod.prepare(source="ngsim", path=src, task="highway", out=tmp_path / "o",
                        build_tfds=False, split_by="agent")
    advised_counts = []
    real = store.advise_random
    monkeypatch.setattr(store, "advise_random",
                        lambda arrays: advised_counts.append(real(arrays)) or advised_counts[-1])
    plain = forecast_source(tmp_path / "o", None, "train", text_dim=8)
    assert advised_counts == []  # readahead stays on unless asked
    advised = forecast_source(tmp_path / "o", None, "train", text_dim=8, random_access=True)
    assert len(advised_counts) == 1 and advised_counts[0] >= 10  # every window field
    # every window field is a memory map (MADV_RANDOM set on each; Linux has madvise)
    maps = [v for v in advised.arrays.values() if isinstance(v, np.memmap)]
    assert len(maps) >= 10 and store.advise_random(maps) == len(maps)
    again = pickle.loads(pickle.dumps(advised))  # a grain worker advises its own maps
    idx = np.array([5, 1, 4, 0])
    for k, v in plain.gather(idx).items():
        np.testing.assert_array_equal(v, advised.gather(idx)[k], err_msg=k)
        np.testing.assert_array_equal(v, again.gather(idx)[k], err_msg=k)
