"""Text at full size: sharded / multi-process teacher and encoder, the student's sample."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cotdrive_jax.data import store
from cotdrive_jax.lm import sft_data
from cotdrive_jax.text import build_dataset as bd
from cotdrive_jax.text import features as F
from cotdrive_jax.text.jsonl import read_jsonl
from tests.fake_encoder import FakeEncoder
from tests.window_fixtures import small_task, write_prepared

COUNTS = {"train": 14, "val": 5, "test": 6}
SPLITS = tuple(COUNTS)


def HashEncoder(**kw) -> FakeEncoder:  # noqa: N802 (reads as the class it builds)
    """The shared fake encoder under this file's id and size (picklable for --workers)."""
    return FakeEncoder(model_id="hash@0", hidden=5, **kw)


@pytest.fixture(scope="module")
def windows(tmp_path_factory):
    return write_prepared(tmp_path_factory.mktemp("w") / "windows", small_task("highway"),
                          COUNTS, seed=5)


@pytest.fixture(scope="module")
def unsharded(windows, tmp_path_factory):
    out = tmp_path_factory.mktemp("t") / "text"
    bd.build_text_dataset(windows=windows, out=out, progress=False, batch=4)
    return out


def _same_bytes(a, b, splits=SPLITS):
    for s in splits:
        assert (a / f"{s}.jsonl").read_bytes() == (b / f"{s}.jsonl").read_bytes(), s


def test_two_shards_merge_to_the_unsharded_bytes(windows, unsharded, tmp_path):
    out = tmp_path / "text"
    first = bd.build_text_dataset(windows=windows, out=out, progress=False, batch=4,
                                  shard=(1, 2))
    assert first["pending"] == list(SPLITS) and not (out / "train.jsonl").exists()
    assert [r["index"] for r in read_jsonl(out / "shards" / "train.1-of-2.jsonl")] == \
        list(range(1, 14, 2))
    meta = bd.build_text_dataset(windows=windows, out=out, progress=False, batch=4,
                                 shard=(0, 2))  # the last to finish merges
    _same_bytes(out, unsharded)
    assert meta["counts"] == COUNTS and meta["shards"] == 2
    assert not (out / "shards").exists()
    # Any shard rerun afterwards is a no-op returning the merged meta.
    assert bd.build_text_dataset(windows=windows, out=out, progress=False, batch=4,
                                 shard=(1, 2)) == meta
    # With a limit, the shards split the spread windows and merge to the same bytes.
    lim, ref = tmp_path / "lim", tmp_path / "ref"
    bd.build_text_dataset(windows=windows, out=ref, limit=5, progress=False)
    for k in (0, 1, 2):
        bd.build_text_dataset(windows=windows, out=lim, limit=5, progress=False, shard=(k, 3))
    _same_bytes(lim, ref)


def test_a_killed_shard_redoes_only_its_remainder(windows, unsharded, tmp_path,
                                                   monkeypatch):
    from cotdrive_jax.text.teachers import analytic

    out = tmp_path / "text"
    bd.build_text_dataset(windows=windows, out=out, progress=False, batch=2, shard=(0, 2),
                          splits=("train",))
    real = analytic.AnalyticTeacher.annotate_many
    asked: list = []

    def dies_on_third_chunk(self, facts, *, cot=True):
        if len(asked) >= 4:
            raise KeyboardInterrupt("killed")
        asked.extend(facts)
        yield from real(self, facts, cot=cot)

    monkeypatch.setattr(analytic.AnalyticTeacher, "annotate_many", dies_on_third_chunk)
    with pytest.raises(KeyboardInterrupt):
        bd.build_text_dataset(windows=windows, out=out, progress=False, batch=2,
                              shard=(1, 2), splits=("train",))
    partial = out / "shards" / "train.1-of-2.jsonl.partial"
    assert [r["index"] for r in read_jsonl(partial)] == [1, 3, 5, 7]
    with partial.open("ab") as f:
        f.write(b'{"id": "torn')  # and a torn last line, as a kill mid-write leaves
    asked.clear()

    def counting(self, facts, *, cot=True):
        asked.extend(facts)
        yield from real(self, facts, cot=cot)

    monkeypatch.setattr(analytic.AnalyticTeacher, "annotate_many", counting)
    meta = bd.build_text_dataset(windows=windows, out=out, progress=False, batch=2,
                                 shard=(1, 2), splits=("train",))
    assert len(asked) == 7 - 4  # shard 1 holds 7 windows; 4 were done before the kill
    assert meta["counts"] == {"train": 14}
    _same_bytes(out, unsharded, ("train",))


def test_workers_run_shard_processes_and_merge(windows, unsharded, tmp_path):
    out = tmp_path / "text"
    meta = bd.build_text_dataset(windows=windows, out=out, progress=False, batch=4,
                                 workers=2)
    _same_bytes(out, unsharded)
    assert meta["counts"] == COUNTS and meta["shards"] == 2
    with pytest.raises(ValueError, match="do not also pass"):
        bd.build_text_dataset(windows=windows, out=out, workers=2, shard=(0, 2))


def _text_dataset(folder, n=40):
    """Records with many repeated annotation texts (5 distinct per split, shared too)."""
    folder.mkdir(parents=True)
    for s, rows in (("train", n), ("test", n // 2)):
        recs = [{"id": f"{s}{i}", "index": i, "annotation": f"scene {(i * 7) % 5}"}
                for i in range(rows) if i != 3]  # window 3 not annotated: a NaN row
        (folder / f"{s}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    return folder


def test_sharded_encoder_encodes_each_text_once_and_matches(tmp_path):
    ref = F.encode_dataset(_text_dataset(tmp_path / "ref"), encoder=(one := HashEncoder()))
    assert sorted(one.seen) == [f"scene {i}" for i in range(5)]  # each distinct text once
    data = _text_dataset(tmp_path / "data")
    encoders = [HashEncoder(), HashEncoder()]
    assert F.encode_dataset(data, encoder=encoders[0], shard=(0, 2), shard_size=2) == {}
    paths = F.encode_dataset(data, encoder=encoders[1], shard=(1, 2), shard_size=2)
    a, b = encoders[0].seen, encoders[1].seen
    assert not set(a) & set(b) and sorted(a + b) == sorted(one.seen)  # once, over both
    for s in ("train", "test"):
        got, want = np.load(paths[s]), np.load(ref[s])
        assert got.shape == want.shape and np.isnan(got[3]).all()
        np.testing.assert_allclose(got, want)
    assert not list((paths["train"].parent / F.DONE).glob("*"))


def test_killed_encoder_shard_resumes_and_workers_match(tmp_path):
    texts = [f"text {i}" for i in range(30)]
    data = tmp_path / "data"
    data.mkdir()
    (data / "train.jsonl").write_text("".join(
        json.dumps({"id": str(i), "index": i, "annotation": t}) + "\n"
        for i, t in enumerate(texts)))
    mine = [t for t in texts if F.key_shard(F.text_key("hash@0", "max", t), 2) == 0]
    killed = HashEncoder(fail_after=2)
    with pytest.raises(KeyboardInterrupt):
        F.encode_dataset(data, encoder=killed, shard=(0, 2), shard_size=3)
    assert killed.seen == mine[:6]  # two shards of 3 committed, then the kill
    resumed = HashEncoder()
    assert F.encode_dataset(data, encoder=resumed, shard=(0, 2), shard_size=3) == {}
    assert resumed.seen == mine[6:]
    # --workers 2 over a fresh copy: two spawned processes, then this one assembles.
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    (fresh / "train.jsonl").write_bytes((data / "train.jsonl").read_bytes())
    paths = F.encode_dataset(fresh, encoder=HashEncoder(), workers=2, shard_size=4)
    want = np.stack([HashEncoder().vector(t) for t in texts])
    np.testing.assert_allclose(F.load_features(fresh, "train"), want)
    assert paths["train"].name == "train.npy"


def test_text_sample_deterministic_sized_separate_and_trainable(windows, tmp_path,
                                                                 capsys):
    other = write_prepared(tmp_path / "other", small_task("highway"),
                           {"train": 28, "val": 6}, seed=11)
    a = bd.build_text_sample(windows=[windows, other], out=tmp_path / "a", sample=12,
                             progress=False)
    b = bd.build_text_sample(windows=[windows, other], out=tmp_path / "b", sample=12,
                             progress=False)
    assert b["counts"] == a["counts"] and b["balance"] == a["balance"]
    assert a["sizes"] == [4, 8]  # 12 in proportion to 14 and 28 train windows
    assert a["counts"] == {"train": 12, "val": 2}  # and 10% as many from the val splits
    for s in ("train", "val"):
        assert (tmp_path / "a" / f"{s}.jsonl").read_bytes() == \
            (tmp_path / "b" / f"{s}.jsonl").read_bytes()
    assert not (tmp_path / "a" / "test.jsonl").exists() and a["kind"] == "text_sample"
    recs = read_jsonl(tmp_path / "a" / "train.jsonl")
    arrays = store.load_split(other, "train")
    picked = [r["index"] for r in recs if r["source"] == "fixture"][4:]
    assert picked == sorted(bd.sample_indices(arrays, 8).tolist())
    assert len({arrays["frame"][i] for i in picked}) == 8  # spread in time
    assert set(a["balance"]) == {"fixture[0]", "fixture[1]", "all"}  # same source twice
    assert abs(sum(a["balance"]["all"]["lateral"]["sample"].values()) - 1) < 1e-3
    assert len(sft_data.read_records(tmp_path / "a", "train")) == 12  # what finetune reads
    assert len(sft_data.read_records(tmp_path / "a", "val")) == 2
    # The CLI with one folder: N from that folder, balance printed.
    bd.main(["--windows", str(windows), "--text-sample", "5", "--out", str(tmp_path / "c"),
             "--no-progress"])
    out = capsys.readouterr().out
    assert "train 5" in out and "label balance" in out
    with pytest.raises(SystemExit):
        bd.main(["--windows", str(windows), "--text-sample", "5", "--features", "--out",
                 str(tmp_path / "d")])


def test_paper_sample_sizes():
    assert bd.sample_sizes("paper", ["ngsim", "highd"], [1, 1]) == [4327, 2279]
    assert bd.sample_sizes("paper", ["highd", "ngsim"], [1, 1]) == [2279, 4327]
    assert bd.sample_sizes("paper", ["highd"], [1]) == [2279]
    assert bd.sample_sizes("paper", ["a", "b"], [1, 1]) == [4327, 2279]  # by order
    with pytest.raises(ValueError, match="paper"):
        bd.sample_sizes("paper", ["sumo"], [1])
    assert bd.sample_sizes(10, ["x", "y", "z"], [1, 1, 1]) == [4, 3, 3]
    assert bd.parse_shard("3/4") == (3, 4)
    with pytest.raises(ValueError):
        bd.parse_shard("4/4")


def test_cli_workers_with_a_real_encoder(windows, tmp_path, capsys):
    """build_dataset --workers 2 --features: two teacher processes, two encoder
    processes (a tiny random BERT), the same features as one process."""
    pytest.importorskip("torch")
    from cotdrive_jax.text.encoder import load_text_encoder
    from tests.bert_fixtures import make_tiny_bert

    folder = make_tiny_bert(tmp_path / "enc")
    out = tmp_path / "text"
    bd.main(["--windows", str(windows), "--out", str(out), "--workers", "2", "--features",
             "--encoder", str(folder), "--dtype", "float32", "--split", "val",
             "--no-progress"])
    assert "features: val" in capsys.readouterr().out
    texts = [r["annotation"] for r in read_jsonl(out / "val.jsonl")]
    want = load_text_encoder(folder, dtype="float32").encode(texts)
    np.testing.assert_allclose(F.load_features(out, "val"), want, atol=1e-5)
