"""Feature cache: hits, dedup, resume after a kill, dataset alignment, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cotdrive_jax.text import features as F
from tests.fake_encoder import FakeEncoder


def test_hit_does_not_recompute_and_dedups(tmp_path):
    enc = FakeEncoder()
    cache = F.FeatureCache(tmp_path / "c", enc, shard_size=3)
    texts = ["a", "b", "a", "c", "b", "d"]
    got = cache.get_many(texts)
    assert sorted(enc.seen) == ["a", "b", "c", "d"]  # each distinct text encoded once
    np.testing.assert_array_equal(got, np.stack([enc.vector(t) for t in texts]))
    enc.seen.clear()
    again = F.FeatureCache(tmp_path / "c", enc).get_many(["d", "a"])  # a fresh process
    assert enc.seen == []
    np.testing.assert_array_equal(again, got[[5, 0]])
    assert len(cache) == 4 and "c" in cache and "e" not in cache


def test_key_depends_on_encoder_and_pool(tmp_path):
    keys = {F.text_key(m, p, "x") for m in ("a@1", "a@2") for p in ("max", "mean")}
    assert len(keys) == 4
    assert F.text_key("ab", "c", "x") != F.text_key("a", "bc", "x")
    F.FeatureCache(tmp_path, FakeEncoder()).get_many(["x"])
    with pytest.raises(ValueError, match=r"index\.json: cache of .*fake@0"):
        F.FeatureCache(tmp_path, FakeEncoder(model_id="other@1"))
    with pytest.raises(ValueError, match="index.json"):
        F.FeatureCache(tmp_path, FakeEncoder(pool="mean"))


def test_resume_after_kill_keeps_finished_shards(tmp_path):
    texts = [f"text {i}" for i in range(10)]
    killed = FakeEncoder(fail_after=2)  # dies on the third chunk of 3
    with pytest.raises(KeyboardInterrupt):
        F.FeatureCache(tmp_path, killed, shard_size=3).get_many(texts)
    assert killed.seen == texts[:6]
    # A leftover temp file of the chunk in flight must not be read as a shard.
    (tmp_path / F.SHARDS / ".abc.npz.xyz.tmp").write_bytes(b"partial")
    resumed = FakeEncoder()
    out = F.FeatureCache(tmp_path, resumed, shard_size=3).get_many(texts)
    assert resumed.seen == texts[6:]
    np.testing.assert_array_equal(out, np.stack([resumed.vector(t) for t in texts]))


def test_shard_committed_but_not_indexed_is_adopted(tmp_path):
    enc = FakeEncoder()
    F.FeatureCache(tmp_path, enc, shard_size=2).get_many(["a", "b", "c"])
    index = json.loads((tmp_path / F.INDEX).read_text())
    assert len(index["shards"]) == 2
    # As if killed between renaming the last shard into place and rewriting index.json.
    (tmp_path / F.INDEX).write_text(json.dumps({**index, "shards": index["shards"][:1]}))
    enc.seen.clear()
    cache = F.FeatureCache(tmp_path, enc)
    assert len(cache) == 3 and enc.seen == []
    assert len(json.loads((tmp_path / F.INDEX).read_text())["shards"]) == 2
    # A listed shard deleted by hand is dropped with a warning and re-encoded.
    (tmp_path / F.SHARDS / index["shards"][0]["file"]).unlink()
    cache = F.FeatureCache(tmp_path, enc)
    cache.get_many(["a", "b", "c"])
    assert sorted(enc.seen) == ["a", "b"]


def write_split(path: Path, records) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def test_encode_dataset_rows_follow_record_index(tmp_path):
    enc = FakeEncoder()
    # Out of order, one duplicate annotation text, and window 3 not annotated.
    train = [{"id": f"w{i}", "index": i, "annotation": f"scene {i % 4}"} for i in (4, 0, 2, 1, 5)]
    write_split(tmp_path / "train.jsonl", train)
    write_split(tmp_path / "test.jsonl", [{"id": "t0", "index": 0, "annotation": "scene 9"}])
    paths = F.encode_dataset(tmp_path, encoder=enc)
    assert set(paths) == {"train", "test"}
    slug = F.feature_slug(enc.model_id, enc.pool)
    assert paths["train"] == tmp_path / "features" / slug / "train.npy"
    table = F.load_features(tmp_path, "train")
    assert table.shape == (6, enc.hidden_size) and table.dtype == np.float32
    for rec in train:
        np.testing.assert_array_equal(table[rec["index"]], enc.vector(rec["annotation"]))
    assert np.isnan(table[3]).all()
    # Distinct texts only: scene 0 (windows 0, 4), 1 (1, 5), 2, and the test split's 9.
    assert sorted(enc.seen) == ["scene 0", "scene 1", "scene 2", "scene 9"]
    meta = json.loads((paths["train"].parent / "features.json").read_text())
    assert meta["splits"]["train"] == {"rows": 6, "records": 5, "unannotated_rows": 1,
                                       "source": "train.jsonl"}
    with pytest.raises(FileNotFoundError, match="val"):
        F.load_features(tmp_path, "val")


def test_encode_dataset_bad_records_are_named(tmp_path):
    enc = FakeEncoder()
    write_split(tmp_path / "train.jsonl", [{"id": "w0", "index": 0, "annotation": "x"},
                                           {"id": "w1", "index": 1}])
    with pytest.raises(ValueError, match=r"train\.jsonl: record 2 \(id w1\): field "
                                         r"'annotation' must be a string"):
        F.encode_dataset(tmp_path, encoder=enc)
    write_split(tmp_path / "train.jsonl", [{"id": "w0", "index": 0, "annotation": "x"},
                                           {"id": "w1", "index": 0, "annotation": "y"}])
    with pytest.raises(ValueError, match="index 0 already used by record 1"):
        F.encode_dataset(tmp_path, encoder=enc)
    write_split(tmp_path / "train.jsonl", [{"id": "w0", "index": "0", "annotation": "x"}])
    with pytest.raises(ValueError, match="'index' must be a non-negative integer"):
        F.encode_dataset(tmp_path, encoder=enc)
    with pytest.raises(ValueError, match="pool='mean' but the encoder pools with 'max'"):
        F.encode_dataset(tmp_path, encoder=enc, pool="mean")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="none of"):
        F.encode_dataset(tmp_path / "empty", encoder=enc)


def test_several_encoders_need_a_slug(tmp_path):
    write_split(tmp_path / "val.jsonl", [{"id": "w0", "index": 0, "annotation": "x"}])
    F.encode_dataset(tmp_path, encoder=FakeEncoder())
    F.encode_dataset(tmp_path, encoder=FakeEncoder(pool="mean"))
    with pytest.raises(ValueError, match="several encoders"):
        F.load_features(tmp_path, "val")
    a = F.load_features(tmp_path, "val", slug=F.feature_slug("fake@0", "max"))
    assert a.shape == (1, 6)


def test_cli_with_a_real_encoder(tmp_path, capsys):
    pytest.importorskip("torch")
    from cotdrive_jax.text.encoder import load_text_encoder
    from tests.bert_fixtures import make_tiny_bert

    folder = make_tiny_bert(tmp_path / "enc")
    data = tmp_path / "data"
    data.mkdir()
    texts = ["the target car keeps lane", "a truck ahead", "the target car keeps lane"]
    write_split(data / "test.jsonl", [{"id": f"w{i}", "index": i, "annotation": t}
                                      for i, t in enumerate(texts)])
    F.main(["--dataset", str(data), "--encoder", str(folder), "--pool", "mean",
            "--no-progress"])
    assert "test:" in capsys.readouterr().out
    want = load_text_encoder(folder, pool="mean").encode(texts)
    np.testing.assert_allclose(F.load_features(data, "test"), want, atol=1e-6)
    with pytest.raises(SystemExit):
        F.main(["--dataset", str(tmp_path / "missing")])


def test_progress_moves_per_batch_not_per_shard(tmp_path, monkeypatch):
    """The bar advances as each encoder batch comes back, from the first one (a shard of
    4,096 texts at ~17 texts/s would otherwise sit at 0% for minutes)."""
    import tqdm

    updates = []

    class Bar:
        def __init__(self, total, **kw):
            self.total = total

        def update(self, k):
            updates.append(k)

        def close(self):
            pass

    monkeypatch.setattr(tqdm, "tqdm", Bar)
    cache = F.FeatureCache(tmp_path / "c", FakeEncoder(), shard_size=10, batch_size=4)
    cache.get_many([f"text {i}" for i in range(13)], progress=True)
    assert updates == [4, 4, 2, 3]  # shard 1: batches 4 4 2; shard 2: 3
