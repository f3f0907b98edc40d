"""TFDS ArrayRecord build of prepared windows and the grain loader over it."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from cotdrive_jax.data import pipeline, store, tfds_builders
from cotdrive_jax.data import tasks as tasks_lib
from tests import window_fixtures

COUNTS = {"train": 40, "val": 10, "test": 12}


@pytest.fixture(scope="module")
def task():
    return window_fixtures.small_task()


@pytest.fixture(scope="module")
def prepared(tmp_path_factory, task):
    root = tmp_path_factory.mktemp("prepared")
    window_fixtures.write_prepared(root, task, COUNTS)
    # Unique ids so tests can tell windows apart.
    for split in COUNTS:
        arrays = store.load_split(root, split)
        arrays["frame"] = np.arange(len(arrays["frame"]), dtype=np.int64) + 1000 * (
            tasks_lib.SPLITS.index(split))
        store.save_split(root, split, arrays)
    tfds_builders.build_tfds(root)
    return root


def _close(it):
    if hasattr(it, "close"):
        it.close()


def _take(loader, k):
    it = iter(loader)
    out = [next(it) for _ in range(k)]
    _close(it)
    return out


def _same_batches(a, b):
    if len(a) != len(b):
        return False
    return all(set(x) == set(y) and all(np.array_equal(x[k], y[k]) for k in x)
               for x, y in zip(a, b, strict=True))


def test_fixture_matches_schema(task):
    w = window_fixtures.make_windows(task, 5)
    for k, (shape, dtype) in tasks_lib.window_schema(task).items():
        assert w[k].shape == (5, *shape) and w[k].dtype == dtype, k
    assert w["agent_valid"][:, 0].all() and w["hist_valid"][:, 0, -1].all()


def test_tfds_equals_npz(prepared, task):
    tfds_dir = prepared / "tfds"
    assert (tfds_dir / "dataset_info.json").exists()
    assert tfds_builders.task_of_build(tfds_dir) == task
    schema = tasks_lib.window_schema(task)
    for split, n in COUNTS.items():
        src = tfds_builders.load_tfds_source(tfds_dir, split)
        assert len(src) == n
        ref = store.load_split(prepared, split)
        rows = [src[i] for i in range(n)]
        for k, (shape, dtype) in schema.items():
            got = np.stack([np.asarray(r[k]) for r in rows])
            assert got.dtype == ref[k].dtype == dtype, k
            assert got.shape == (n, *shape), k
            assert np.array_equal(got, ref[k]), k
        # The fast batch reader returns the same arrays as tfds's own decoding.
        idx = np.random.default_rng(0).permutation(n)[: min(n, 9)]
        fast = tfds_builders.BatchReader(src)(idx)
        for k in schema:
            assert fast[k].dtype == ref[k].dtype and np.array_equal(fast[k], ref[k][idx]), k
            assert fast[k].flags.writeable


def test_build_replaces_atomically(tmp_path, task):
    root = window_fixtures.write_prepared(tmp_path / "p", task, {"train": 6, "val": 2,
                                                                 "test": 3})
    out = tfds_builders.build_tfds(root)
    assert len(tfds_builders.load_tfds_source(out, "test")) == 3
    # A failing rebuild (a split is missing) leaves the previous build intact.
    shutil.rmtree(store.split_dir(root, "val"))
    with pytest.raises(FileNotFoundError):
        tfds_builders.build_tfds(root)
    assert len(tfds_builders.load_tfds_source(out, "val")) == 2
    leftovers = [p.name for p in out.parent.iterdir() if p.name.startswith(".")]
    assert leftovers == []
    with pytest.raises(ValueError, match="no split 'nope'"):
        tfds_builders.load_tfds_source(out, "nope")


def test_build_without_meta_infers_fields(tmp_path, task):
    """prepare.py builds before its meta.json exists: fields come from the arrays."""
    root = tmp_path / "p"
    for split, n in {"train": 5, "val": 2, "test": 2}.items():
        store.save_split(root, split, window_fixtures.make_windows(task, n, split=split))
    out = tfds_builders.build_tfds(root)
    assert tfds_builders.task_of_build(out) is None
    src = tfds_builders.load_tfds_source(out, "train")
    ref = store.load_split(root, "train")
    assert all(np.array_equal(src[4][k], ref[k][4]) for k in ref)
    out2 = tfds_builders.build_tfds(root, out_dir=tmp_path / "t2", task=task)
    assert tfds_builders.task_of_build(out2) == task


@pytest.mark.parametrize("kind", ["array", "tfds"])
def test_loader_batches(prepared, task, kind):
    src = (pipeline.ArraySource.from_dir(prepared, "train") if kind == "array"
           else tfds_builders.load_tfds_source(prepared / "tfds", "train"))
    ref = store.load_split(prepared, "train")
    loader = pipeline.make_loader(src, batch_size=8, shuffle=False, num_epochs=1,
                                  shard_index=0, shard_count=1)
    batches = list(loader)
    assert len(batches) == 40 // 8 == pipeline.batches_per_epoch(40, 8)
    schema = tasks_lib.window_schema(task)
    for b, batch in enumerate(batches):
        assert set(batch) == set(schema)
        for k, (shape, dtype) in schema.items():
            assert batch[k].shape == (8, *shape) and batch[k].dtype == dtype, k
            assert np.array_equal(batch[k], ref[k][8 * b: 8 * b + 8]), k
    # The masks travel with the data, and masked entries stay zero.
    hb = batches[0]
    assert hb["hist_valid"].dtype == bool and not hb["hist"][~hb["hist_valid"]].any()


def test_loader_remainder_and_epochs(prepared):
    src = pipeline.ArraySource.from_dir(prepared, "test")  # 12 windows
    kept = list(pipeline.make_loader(src, batch_size=5, shuffle=False, num_epochs=1,
                                     drop_remainder=False, shard_index=0, shard_count=1,
                                     prefetch=0))
    assert [len(b["lat"]) for b in kept] == [5, 5, 2]
    # Infinite repeat with drop_remainder: every batch full, epochs run on.
    full = _take(pipeline.make_loader(src, batch_size=5, shuffle=True, seed=1,
                                      shard_index=0, shard_count=1), 6)
    assert all(len(b["lat"]) == 5 for b in full)
    frames = np.concatenate([b["frame"] for b in full])
    # Each epoch (12 consecutive draws) is a permutation of the split.
    assert sorted(frames[:12]) == sorted(src.arrays["frame"])
    assert sorted(frames[12:24]) == sorted(src.arrays["frame"])
    assert not np.array_equal(frames[:12], frames[12:24])  # reshuffled per epoch


def test_shuffle_is_deterministic(prepared):
    src = pipeline.ArraySource.from_dir(prepared, "train")

    def frames(seed):
        loader = pipeline.make_loader(src, batch_size=8, shuffle=True, seed=seed,
                                      num_epochs=1, shard_index=0, shard_count=1)
        return np.concatenate([b["frame"] for b in loader])

    a, b, c = frames(7), frames(7), frames(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert sorted(a) == sorted(src.arrays["frame"])
    assert not np.array_equal(a, np.sort(a))


@pytest.mark.parametrize("shuffle", [False, True])
def test_shards_are_disjoint_and_cover(prepared, shuffle):
    src = pipeline.ArraySource.from_dir(prepared, "train")
    seen = []
    for k in range(2):
        loader = pipeline.make_loader(src, batch_size=4, shuffle=shuffle, seed=3,
                                      num_epochs=1, shard_index=k, shard_count=2)
        batches = list(loader)
        assert len(batches) == pipeline.batches_per_epoch(40, 4, shard_count=2) == 5
        seen.append(set(np.concatenate([b["frame"] for b in batches]).tolist()))
    assert not seen[0] & seen[1]
    assert seen[0] | seen[1] == set(src.arrays["frame"].tolist())


def test_uneven_shards_run_equal_steps(prepared):
    src = pipeline.ArraySource.from_dir(prepared, "test")  # 12 windows, 5 shards
    lengths = [len(list(pipeline.make_loader(src, batch_size=2, shuffle=True, seed=0,
                                             num_epochs=1, shard_index=k, shard_count=5)))
               for k in range(5)]
    assert lengths == [1] * 5  # 12 // 5 = 2 windows each, the 2 spare dropped


def test_default_shard_is_jax_process(prepared):
    src = pipeline.ArraySource.from_dir(prepared, "val")
    assert pipeline.default_shard() == (0, 1)
    assert len(list(pipeline.make_loader(src, batch_size=5, shuffle=False,
                                         num_epochs=1))) == 2
    with pytest.raises(ValueError, match="both"):
        pipeline.make_loader(src, batch_size=5, shuffle=False, shard_index=0)


@pytest.mark.parametrize("kind", ["array", "tfds"])
def test_iterator_state_restores(prepared, tmp_path, kind):
    def make():
        src = (pipeline.ArraySource.from_dir(prepared, "train") if kind == "array"
               else tfds_builders.load_tfds_source(prepared / "tfds", "train"))
        return pipeline.make_loader(src, batch_size=8, shuffle=True, seed=11,
                                    shard_index=0, shard_count=1)

    it = iter(make())
    for _ in range(7):  # past the first epoch (5 batches)
        next(it)
    state = it.get_state()
    json.dumps(state)  # JSON-able, as grain's orbax handler writes it
    pipeline.save_iterator_state(it, tmp_path / "state.json")
    expected = [next(it) for _ in range(3)]
    _close(it)

    fresh = iter(make())
    fresh.set_state(state)
    assert _same_batches([next(fresh) for _ in range(3)], expected)
    _close(fresh)
    from_file = pipeline.restore_iterator_state(iter(make()), tmp_path / "state.json")
    assert _same_batches([next(from_file) for _ in range(3)], expected)
    _close(from_file)


def test_orbax_checkpoint_manager_roundtrip(prepared, tmp_path):
    grain = pytest.importorskip("grain")
    ocp = pytest.importorskip("orbax.checkpoint")
    src = pipeline.ArraySource.from_dir(prepared, "train")

    def make():
        return iter(pipeline.make_loader(src, batch_size=8, shuffle=True, seed=5,
                                         shard_index=0, shard_count=1))

    it = make()
    for _ in range(3):
        next(it)
    with ocp.CheckpointManager(tmp_path / "ckpt") as mngr:
        mngr.save(3, args=ocp.args.Composite(
            data=grain.checkpoint.CheckpointSave(item=it)))
        mngr.wait_until_finished()
    assert list((tmp_path / "ckpt").glob("3/data/process_0-of-1.json"))
    expected = next(it)
    _close(it)
    restored = make()
    with ocp.CheckpointManager(tmp_path / "ckpt") as mngr:
        mngr.restore(3, args=ocp.args.Composite(
            data=grain.checkpoint.CheckpointRestore(item=restored)))
    assert _same_batches([next(restored)], [expected])
    _close(restored)


def test_worker_processes_match_in_process(prepared):
    """grain worker processes unpickle the sources (ArraySource by path, TFDS by files)."""
    for src in (pipeline.ArraySource.from_dir(prepared, "train"),
                tfds_builders.load_tfds_source(prepared / "tfds", "train")):
        kw = dict(batch_size=8, shuffle=True, seed=2, num_epochs=1, shard_index=0,
                  shard_count=1)
        ref = list(pipeline.make_loader(src, **kw))
        it = iter(pipeline.make_loader(src, worker_count=2, **kw))
        got = [{k: np.asarray(v) for k, v in b.items()} for b in it]
        _close(it)
        assert _same_batches(got, ref)


def test_array_source_checks(task, tmp_path):
    w = window_fixtures.make_windows(task, 4)
    src = pipeline.ArraySource(w, task=task)
    assert len(src) == 4 and src[3]["lat"].shape == () and src[-1]["hist"].shape == (
        4, 6, 6)
    with pytest.raises(IndexError, match="window 4 out of range for 4"):
        src[4]
    bad = dict(w, hist=w["hist"][:, :, :3])
    with pytest.raises(ValueError, match="'hist'"):
        pipeline.ArraySource(bad, task=task)
    with pytest.raises(ValueError, match="fewer than one batch"):
        pipeline.make_loader(src, batch_size=8, shuffle=False, num_epochs=1,
                             shard_index=0, shard_count=1)


def test_empty_split_builds_and_reads_empty(tmp_path, task):
    root = window_fixtures.write_prepared(tmp_path / "p", task, {"train": 4, "val": 0,
                                                                 "test": 2})
    out = tfds_builders.build_tfds(root)
    val = tfds_builders.load_tfds_source(out, "val")
    assert len(val) == 0
    assert len(tfds_builders.load_tfds_source(out, "train")) == 4
    with pytest.raises(ValueError, match="no windows"):
        pipeline.make_loader(val, batch_size=2, shuffle=False, shard_index=0, shard_count=1)
    nothing = window_fixtures.write_prepared(tmp_path / "q", task, {"train": 0, "val": 0,
                                                                    "test": 0})
    with pytest.raises(ValueError, match="no windows in any"):
        tfds_builders.build_tfds(nothing)
