"""Build Highway-Text / Urban-Text: teacher annotations of prepared windows, as JSONL.

    python -m cotdrive_jax.text.build_dataset --windows DIR --teacher analytic --out DIR \
        [--no-cot] [--limit N] [--option KEY=VALUE ...] [--features] [--encoder FOLDER]

Writes OUT/{train,val,test}.jsonl, one record per window, in window order:
  id          stable window id "r<recording>-a<agent>-f<frame>"
  index       the window's row in its split of --windows (features align with it)
  split, recording, agent_id, frame, t0
  label       the ground-truth maneuver names (for agreement checks; not in any prompt)
  prompt      the student's single-turn prompt (scene facts + the annotation request)
  steps       per-step teacher answers (CoT), or {} (no-CoT)
  annotation  the final annotation (fixed sections, parsed by text.dialogue)
  teacher, teacher_version, cot
and OUT/meta.json. The splits are the window splits (70/10/20 by vehicle, data/splits.py).

Resumable (text/split_writer.py, shared with lm.annotate): records are appended to
OUT/{split}.jsonl.partial with an fsync per batch; a rerun with the same arguments skips
the windows already annotated (a torn last line from a kill is dropped), and a split is
renamed into place only once complete. Different arguments (teacher, version, options,
limit, ...) against an existing OUT stop with an error unless --force starts over; a
restart keeps the content-keyed feature cache.

A scene whose answers the section parser keeps rejecting (after the backend's re-asks) is
listed in OUT/{split}.failed.jsonl with its window id and the error, and the build goes
on; bad windows and an endpoint that stays down stop it instead, losing nothing written.
The openai teacher's answer cache defaults to OUT.answers.jsonl beside OUT, so paid
answers survive --force and a killed run asks nothing twice.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cotdrive_jax import cli_logging
from cotdrive_jax.data import store
from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL, SPLITS
from cotdrive_jax.dtypes import CHOICES as DTYPE_CHOICES
from cotdrive_jax.io_utils import OUTPUT_MARKER, check_replaceable, mark_output, write_json
from cotdrive_jax.text import dialogue
from cotdrive_jax.text.agreement import spread_indices
from cotdrive_jax.text.facts import facts_from_split
from cotdrive_jax.text.jsonl import read_jsonl
from cotdrive_jax.text.split_writer import FEATURES_DIR, SplitWriter, prepare_out
from cotdrive_jax.text.teachers import get_teacher, parse_options

log = logging.getLogger(__name__)

DATASET_NAMES = {"highway": "Highway-Text", "urban": "Urban-Text"}


def dataset_name(task_name: str) -> str:
    return DATASET_NAMES.get(task_name, f"{task_name.capitalize()}-Text")


def windows_fingerprint(windows: Path) -> str:
    """Hash of the windows' meta.json: it records inputs, options, seed and counts."""
    return hashlib.sha256((windows / "meta.json").read_bytes()).hexdigest()[:16]


def window_id(arrays: dict[str, np.ndarray], i: int) -> str:
    rec, agent, frame = (int(arrays[k][i]) for k in ("recording", "agent_id", "frame"))
    return f"r{rec}-a{agent}-f{frame}"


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


def _build_split(*, windows: Path, out: Path, split: str, task, teacher, cot: bool,
                 limit: int | None, batch: int, progress: bool,
                 among: Sequence[int] | None = None) -> int:
    writer = SplitWriter(out, split)
    if (finished := writer.finished()) is not None:
        return finished.records
    arrays = store.load_split(windows, split)

    def annotate(chunk: np.ndarray) -> tuple[list[dict], list[dict]]:
        facts = facts_from_split(arrays, task, chunk)
        results, errors = _annotate_chunk(teacher, facts, cot=cot)
        return ([make_record(arrays=arrays, index=int(chunk[k]), split=split, facts=facts[k],
                             result=results[k]) for k in sorted(results)],
                [{"id": window_id(arrays, int(chunk[k])), "index": int(chunk[k]),
                  "split": split, "error": errors[k]} for k in sorted(errors)])

    n = len(arrays["lat"])
    pool = np.arange(n) if among is None else np.asarray(among, np.int64)
    if len(pool) and (pool.min() < 0 or pool.max() >= n):
        raise ValueError(f"{windows}: {split} has {n} windows; `among` names window "
                         f"{int(pool.max() if pool.max() >= n else pool.min())}")
    return writer.write(pool[spread_indices(len(pool), limit)], annotate, chunk=batch,
                        desc=f"{dataset_name(task.name)} {split}", progress=progress,
                        all_failed_is_error=True).records


def build_text_dataset(*, windows: str | Path, out: str | Path, teacher_name: str = "analytic",
                       teacher_options: dict | None = None, cot: bool = True,
                       limit: int | None = None, splits: Sequence[str] = SPLITS,
                       batch: int = 256, force: bool = False, progress: bool = True,
                       among: dict[str, Sequence[int]] | None = None) -> dict:
    """Annotate every (or `limit` per split) window of `windows`; returns meta.json.

    `limit` windows are spread evenly over the split, or over `among[split]` (window
    indices, e.g. those another dataset annotated, so that the two can be paired)."""
    among = {k: sorted(int(i) for i in v) for k, v in (among or {}).items()}
    windows, out = Path(windows), Path(out)
    wmeta = store.load_meta(windows)
    task = store.task_from_meta(wmeta)
    check_replaceable(out)
    options = dict(teacher_options or {})
    if teacher_name == "openai":  # paid answers are always kept, beside OUT by default
        options.setdefault("cache_path", str(out.with_name(f"{out.name}.answers.jsonl")))
    keep = {OUTPUT_MARKER, FEATURES_DIR}
    cache = options.get("cache_path")
    if cache and Path(cache).resolve().parent == out.resolve():
        keep.add(Path(cache).name)
        mark_output(out)  # before the teacher creates its cache file inside OUT
    teacher = get_teacher(teacher_name, **options)
    request = {"windows": str(windows.resolve()), "windows_fingerprint":
               windows_fingerprint(windows), "teacher": teacher.name,
               "teacher_version": teacher.version, "teacher_options": _recorded(options),
               "cot": cot, "limit": limit, "splits": list(splits),
               **({"among": hashlib.sha256(json.dumps(among, sort_keys=True).encode())
                   .hexdigest()[:16]} if among else {})}
    meta_path = out / "meta.json"
    if meta_path.exists() and json.loads(meta_path.read_text()).get("request") == request:
        return json.loads(meta_path.read_text())
    prepare_out(out, request, force, keep)
    t0 = time.perf_counter()
    counts = {s: _build_split(windows=windows, out=out, split=s, task=task, teacher=teacher,
                              cot=cot, limit=limit, batch=batch, progress=progress,
                              among=among.get(s))
              for s in splits}
    failed = {s: len(read_jsonl(out / f"{s}.failed.jsonl")) for s in splits
              if (out / f"{s}.failed.jsonl").exists()}
    meta = {"name": dataset_name(task.name), "task": task.name, "request": request,
            "counts": counts, "failed": failed, "seconds": round(time.perf_counter() - t0, 2),
            "fields": ["id", "index", "split", "recording", "agent_id", "frame", "t0",
                       "label", "prompt", "steps", "annotation", "teacher",
                       "teacher_version", "cot"]}
    write_json(meta_path, meta)
    return meta


SECRET_OPTIONS = ("api_key",)  # never written to disk


def _recorded(options: dict) -> dict:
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


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--windows", type=Path, required=True, help="prepared windows folder")
    p.add_argument("--teacher", default="analytic", help="analytic | openai | local")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--no-cot", action="store_true", help="single-turn prompt (CoT ablation)")
    p.add_argument("--limit", type=int, default=None, help="windows per split (spread evenly)")
    p.add_argument("--split", action="append", choices=SPLITS, default=None,
                   help="only these splits (repeatable; default all)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="teacher option, e.g. model=gpt-4-turbo max_concurrency=8")
    p.add_argument("--features", action="store_true",
                   help="also cache text-encoder features of the annotations")
    p.add_argument("--encoder", default=None, help="HF folder (default: shipped MiniLM)")
    p.add_argument("--pool", default="max", choices=("max", "mean"))
    p.add_argument("--dtype", default="auto", choices=DTYPE_CHOICES,
                   help="encoder compute dtype (auto: bf16 where the machine has native bf16, "
                        "~2.5x faster there, cosine 0.99998; float32 elsewhere)")
    p.add_argument("--force", action="store_true", help="start over if OUT differs")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    cli_logging.setup()
    try:
        meta = build_text_dataset(
            windows=args.windows, out=args.out, teacher_name=args.teacher,
            teacher_options=parse_options(args.option), cot=not args.no_cot,
            limit=args.limit, splits=tuple(args.split or SPLITS), force=args.force,
            progress=not args.no_progress)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
    counts = ", ".join(f"{s} {n}" for s, n in meta["counts"].items())
    print(f"{args.out}: {meta['name']} by {meta['request']['teacher']} "
          f"({'CoT' if meta['request']['cot'] else 'no CoT'}): {counts}")
    if args.features:
        from cotdrive_jax.text.encoder import load_text_encoder
        from cotdrive_jax.text.features import encode_dataset

        encoder = load_text_encoder(args.encoder, pool=args.pool, dtype=args.dtype)
        paths = encode_dataset(args.out, encoder=encoder, pool=args.pool,
                               progress=not args.no_progress)
        print("features: " + ", ".join(f"{s} {p}" for s, p in paths.items()))


if __name__ == "__main__":
    main()
