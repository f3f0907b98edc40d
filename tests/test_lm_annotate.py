"""Student annotations at inference: the text-dataset layout, failures, resume, and a real
(tiny) student end to end."""

from __future__ import annotations

import json

import pytest

from cotdrive_jax.data import store
from cotdrive_jax.lm import annotate
from cotdrive_jax.text import dialogue
from cotdrive_jax.text.annotate_split import window_id
from cotdrive_jax.text.evaluate import paired_texts
from cotdrive_jax.text.jsonl import read_jsonl
from tests.lm_fixtures import dataset_texts, text_dataset, tiny_llama

COUNTS = {"train": 4, "val": 2, "test": 6}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """(windows, teacher text dataset) of a few windows."""
    return text_dataset(tmp_path_factory.mktemp("ann"), COUNTS)


class FakeStudent:
    """Answers with the teacher's annotation, except windows listed in `garble`."""

    def __init__(self, teacher_text, garble=()):
        self.by_prompt = {r["prompt"]: r["annotation"]
                          for r in read_jsonl(teacher_text / "test.jsonl")}
        self.garble = set(garble)
        self.model_id = "fake@0"
        self.version = "student:fake@0+v"
        self.settings = {"decoding": "greedy"}
        self.calls: list[int] = []

    def generate(self, prompts):
        self.calls.append(len(prompts))
        out = []
        for p in prompts:
            k = list(self.by_prompt).index(p)
            out.append("I am not sure." if k in self.garble else self.by_prompt[p])
        return out, [len(t.split()) for t in out]


def test_layout_failures_and_resume(data, tmp_path):
    windows, teacher = data
    out = tmp_path / "student"
    fake = FakeStudent(teacher, garble={2})
    meta = annotate.annotate_windows(student=None, windows=windows, out=out, chunk=4,
                                     annotator=fake, progress=False)
    assert meta["counts"] == {"test": 6} and meta["failed"] == {"test": 1}
    recs = read_jsonl(out / "test.jsonl")
    arrays = store.load_split(windows, "test")
    ref = {r["id"]: r for r in read_jsonl(teacher / "test.jsonl")}
    assert [r["index"] for r in recs] == list(range(6))
    for r in recs:
        assert r["id"] == window_id(arrays, r["index"]) and r["teacher"] == "student:fake@0"
        assert r["prompt"] == ref[r["id"]]["prompt"] and r["teacher_version"] == fake.version
        assert r["parsed"] is (r["index"] != 2)
        if r["parsed"]:
            assert r["annotation"] == ref[r["id"]]["annotation"]
            dialogue.parse_annotation(r["annotation"])
    assert recs[2]["annotation"] == "I am not sure."  # kept: what the student said
    failed = read_jsonl(out / "test.failed.jsonl")
    assert [f["index"] for f in failed] == [2] and "SectionError" in failed[0]["error"]
    # text.evaluate pairs it with the teacher's dataset by id
    ids, cands, refs, missing = paired_texts(pred=out, ref=teacher, split="test")
    assert len(ids) == 6 and missing == 0 and cands[0] == refs[0]

    # A kill mid-split: 3 records and a torn 4th line on disk, no final file.
    lines = (out / "test.jsonl").read_text().splitlines(keepends=True)
    (out / "meta.json").unlink()
    (out / "test.jsonl").unlink()
    (out / "test.jsonl.partial").write_text("".join(lines[:3]) + lines[3][:25])
    again = FakeStudent(teacher, garble={2})
    annotate.annotate_windows(student=None, windows=windows, out=out, chunk=4,
                              annotator=again, progress=False)
    assert again.calls == [3]  # only the missing windows were generated
    assert (out / "test.jsonl").read_text() == "".join(lines)
    assert [f["index"] for f in read_jsonl(out / "test.failed.jsonl")] == [2]
    # Another student against the same OUT is refused unless --force.
    other = FakeStudent(teacher)
    other.model_id, other.version = "other@1", "student:other@1+v"
    with pytest.raises(SystemExit, match="other arguments"):
        annotate.annotate_windows(student=None, windows=windows, out=out, annotator=other,
                                  progress=False)
    dropped = annotate.annotate_windows(student=None, windows=windows, out=tmp_path / "drop",
                                        annotator=FakeStudent(teacher, garble={2, 4}),
                                        drop_unparsed=True, progress=False)
    assert dropped["counts"] == {"test": 4} and dropped["failed"] == {"test": 2}


def test_tiny_student_end_to_end(data, tmp_path):
    """A real (random, tiny) student: KV-cached greedy generation on a few windows, the
    CLI, and the finetune-workdir form of --student."""
    pytest.importorskip("torch")
    windows, teacher = data
    work = tmp_path / "work"
    tiny_llama(work / "student", dataset_texts(teacher))
    out = tmp_path / "out"
    annotate.main(["--student", str(work), "--windows", str(windows), "--out", str(out),
                   "--limit", "3", "--max-new-tokens", "12", "--dtype", "float32",
                   "--batch-size", "4", "--no-progress"])
    meta = json.loads((out / "meta.json").read_text())
    recs = read_jsonl(out / "test.jsonl")
    assert len(recs) == 3 and meta["annotations_per_s"] > 0
    assert meta["request"]["teacher"].startswith("student:work@")
    assert recs[0]["teacher"] == meta["request"]["teacher"]
    assert all(0 < r["new_tokens"] <= 12 and isinstance(r["annotation"], str) for r in recs)
    failed = read_jsonl(out / "test.failed.jsonl")  # a random model writes no annotation
    assert len(failed) == 3 and not any(r["parsed"] for r in recs)
