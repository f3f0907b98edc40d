"""Annotating one split of prepared windows into resumable JSONL records.

`build_split` asks the teacher about a split's wanted windows (all, `limit` of them
spread evenly, those `among` given indices, or shard k of n of them) and appends one
record per window to FOLDER/{name}.jsonl through `split_writer.SplitWriter` (resumable;
scenes whose answers never parse go to {name}.failed.jsonl). The record format
(`make_record`, RECORD_FIELDS) is the one `text.build_dataset` documents; `window_id`,
`windows_fingerprint` and `dataset_name` name windows and datasets the same way wherever
text datasets are read (lm.annotate, the viewer).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cotdrive_jax.data import store
from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL
from cotdrive_jax.io_utils import OUTPUT_MARKER, check_replaceable, mark_output
from cotdrive_jax.text import dialogue
from cotdrive_jax.text.agreement import spread_indices
from cotdrive_jax.text.facts import facts_from_split
from cotdrive_jax.text.split_writer import SplitWriter

DATASET_NAMES = {"highway": "Highway-Text", "urban": "Urban-Text"}


def dataset_name(task_name: str) -> str:
    return DATASET_NAMES.get(task_name, f"{task_name.capitalize()}-Text")


def windows_fingerprint(windows: Path) -> str:
    """Hash of the windows' meta.json: it records inputs, options, seed and counts."""
    return hashlib.sha256((windows / "meta.json").read_bytes()).hexdigest()[:16]


def window_id(arrays: dict[str, np.ndarray], i: int) -> str:
    rec, agent, frame = (int(arrays[k][i]) for k in ("recording", "agent_id", "frame"))
    return f"r{rec}-a{agent}-f{frame}"


RECORD_FIELDS = ("id", "index", "split", "recording", "agent_id", "frame", "t0", "label",
                 "prompt", "steps", "annotation", "teacher", "teacher_version", "cot")


def make_record(*, arrays: dict[str, np.ndarray], index: int, split: str, facts,
                result: dialogue.DialogueResult) -> dict:
    return {
        "id": window_id(arrays, index), "index": int(index), "split": split,
        "recording": int(arrays["recording"][index]),
        "agent_id": int(arrays["agent_id"][index]),
        "frame": int(arrays["frame"][index]), "t0": float(arrays["t0"][index]),
        "label": {"lateral": LATERAL[int(arrays["lat"][index])],
                  "longitudinal": LONGITUDINAL[int(arrays["lon"][index])]},
        "prompt": dialogue.student_prompt(facts),
        "steps": dict(result.answers) if result.cot else {},
        "annotation": result.annotation,
        "teacher": result.teacher, "teacher_version": result.version, "cot": result.cot,
    }


def _annotate_chunk(teacher, facts: list, *, cot: bool) -> tuple[dict, dict]:
    """{k: result} and {k: error} for one chunk. A scene whose answers the section parser
    keeps rejecting is recorded as failed and the build goes on; anything else (bad input,
    an endpoint that stays down) stops it, with everything before it already on disk."""
    results: dict[int, dialogue.DialogueResult] = {}
    try:
        results.update(teacher.annotate_many(facts, cot=cot))
        return results, {}
    except dialogue.SectionError:
        pass
    errors = {}
    for k, f in enumerate(facts):  # one by one, to find the scenes that fail
        if k in results:
            continue
        try:
            results[k] = teacher.annotate(f, cot=cot)
        except dialogue.SectionError as e:
            errors[k] = f"{type(e).__name__}: {e}"
    return results, errors


def build_split(*, windows: Path, out: Path, split: str, task, teacher, cot: bool,
                limit: int | None, batch: int, progress: bool,
                among: Sequence[int] | None = None, shard: tuple[int, int] = (0, 1),
                name: str | None = None, folder: Path | None = None,
                extra: dict | None = None) -> int:
    """Annotate the split's wanted windows (shard k of n: wanted[k::n]) into
    FOLDER/{name}.jsonl (default OUT/{split}.jsonl, or OUT/shards/{split}.{k}-of-{n}.jsonl);
    `extra` fields are added to every record."""
    k, n = shard
    folder = folder or (out if n == 1 else out / SHARDS_DIR)
    if n > 1 and (merged := SplitWriter(out, split).finished()) is not None:
        return merged.records  # every shard of this split is done and merged
    writer = SplitWriter(folder, split, name=name or shard_name(split, shard))
    if (finished := writer.finished()) is not None:
        return finished.records
    arrays = store.load_split(windows, split)

    def annotate(chunk: np.ndarray) -> tuple[list[dict], list[dict]]:
        facts = facts_from_split(arrays, task, chunk)
        results, errors = _annotate_chunk(teacher, facts, cot=cot)
        return ([{**make_record(arrays=arrays, index=int(chunk[k]), split=split,
                                facts=facts[k], result=results[k]), **(extra or {})}
                 for k in sorted(results)],
                [{"id": window_id(arrays, int(chunk[k])), "index": int(chunk[k]),
                  "split": split, "error": errors[k]} for k in sorted(errors)])

    size = len(arrays["lat"])
    pool = np.arange(size) if among is None else np.asarray(among, np.int64)
    if len(pool) and (pool.min() < 0 or pool.max() >= size):
        raise ValueError(f"{windows}: {split} has {size} windows; `among` names window "
                         f"{int(pool.max() if pool.max() >= size else pool.min())}")
    wanted = pool[spread_indices(len(pool), limit)][k::n]
    return writer.write(wanted, annotate, chunk=batch,
                        desc=f"{dataset_name(task.name)} {split}"
                             + (f" {k}/{n}" if n > 1 else ""), progress=progress,
                        all_failed_is_error=True).records


SHARDS_DIR = "shards"  # OUT/shards/{split}.{k}-of-{n}.jsonl[.partial]: one shard's records


def shard_name(split: str, shard: tuple[int, int]) -> str:
    k, n = shard
    return split if n == 1 else f"{split}.{k}-of-{n}"


@contextlib.contextmanager
def locked_output(out: Path):
    """An exclusive flock on OUT's marker: shard processes starting or merging at once
    (on one machine, or a shared file system with flock) take turns."""
    check_replaceable(out)
    mark_output(out)
    with (out / OUTPUT_MARKER).open("a") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


SECRET_OPTIONS = ("api_key",)  # never written to disk


def recorded_options(options: dict) -> dict:
    """Teacher options as recorded in build.json: secrets left out, non-JSON values
    (e.g. the local teacher's generate callable) by type name."""
    out = {}
    for k, v in sorted(options.items()):
        if k in SECRET_OPTIONS:
            continue
        try:
            json.dumps(v)
            out[k] = v
        except TypeError:
            out[k] = f"<{type(v).__name__} {getattr(v, '__qualname__', '')}>".replace(" >", ">")
    return out
