"""Build Highway-Text / Urban-Text: teacher annotations of prepared windows, as JSONL.

    python -m cotdrive_jax.text.build_dataset --windows DIR --teacher analytic --out DIR \
        [--no-cot] [--limit N] [--option KEY=VALUE ...] [--features] [--encoder FOLDER] \
        [--shard K/N | --workers W] [--batch B]
    python -m cotdrive_jax.text.build_dataset --windows NGSIM_DIR --windows HIGHD_DIR \
        --text-sample paper --out SAMPLE_DIR          # the student's fine-tuning sample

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
An endpoint that cannot be reached or refuses (connection refused, bad key, unknown model,
no answer within timeout_s) ends the run with one line, `error: POST <url> ...; check
...` naming the URL and what to check, and exit status 3 (2: bad arguments or input).
The openai teacher's answer cache defaults to OUT.answers.jsonl beside OUT, so paid
answers survive --force and a killed run asks nothing twice.

The analytic teacher gets map context by default where the windows have a lanelet map
(a CommonRoad source, meta.json `source`): `--option map=<--windows>` is added unless a
`map` option is given; `--option map=False` is the history-only teacher (to attribute the
map's gain). Map-less sources (highD / SUMO, NGSIM csv, ApolloScape) are unchanged.

At full size (docs/text_at_scale.md): `--shard K/N` annotates windows K::N of each split
into OUT/shards/{split}.K-of-N.jsonl (resumable on its own, as above); the shard that
finishes last merges the shards streaming (round-robin by `index`) into OUT/{split}.jsonl,
byte-identical to an unsharded build. Shard processes may start and finish at once (an
flock on OUT's marker orders them); each keeps its own answer cache (.shard-K-of-N).
`--workers W` runs shards 0..W-1 of W as spawned processes on this machine and merges.

`--text-sample N|paper` is the other job: N training scenes for the student's fine-
tuning (lm.finetune reads OUT/train.jsonl and OUT/val.jsonl, 10% as many from the val
splits), spread over recordings and time, in their own OUT with the label balance in
meta.json; `paper` is Highway-Text's 4,327 NGSIM + 2,279 highD scenes (give both folders).
"""

from __future__ import annotations

import argparse
import hashlib
import heapq
import json
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from cotdrive_jax import cli_logging, config_loader
from cotdrive_jax.data import store
from cotdrive_jax.data.tasks import SPLITS
from cotdrive_jax.dtypes import CHOICES as DTYPE_CHOICES
from cotdrive_jax.io_utils import (
    OUTPUT_MARKER,
    atomic_path,
    check_replaceable,
    mark_output,
    write_json,
)
from cotdrive_jax.text.annotate_split import (
    RECORD_FIELDS,
    SHARDS_DIR,
    build_split,
    dataset_name,
    locked_output,
    recorded_options,
    shard_name,
    window_id,
    windows_fingerprint,
)
from cotdrive_jax.text.features import encode_dataset
from cotdrive_jax.text.jsonl import count_lines, iter_jsonl
from cotdrive_jax.text.shard_workers import WorkersFailed, check_shard, parse_shard, run_workers
from cotdrive_jax.text.split_writer import FEATURES_DIR, SplitWriter, prepare_out
from cotdrive_jax.text.teachers import get_teacher
from cotdrive_jax.text.teachers.analytic import with_default_map
from cotdrive_jax.text.teachers.openai_chat import OpenAIRequestError
from cotdrive_jax.text.text_sample import (
    build_text_sample,
    format_balance,
    sample_indices,
    sample_sizes,
)

log = logging.getLogger(__name__)

# The pieces of a build live in annotate_split (records, one split), text_sample (the
# student's sample) and shard_workers (K/N, processes); the tests reach some of them
# through this module too.
__all__ = ["EXIT_ENDPOINT", "SplitWriter", "WorkersFailed", "build_text_dataset",
           "build_text_sample", "main", "merge_by_index", "parse_shard", "prepare_out",
           "sample_indices", "sample_sizes", "window_id", "windows_fingerprint"]

def merge_by_index(paths: Sequence[Path], dest: Path) -> int:
    """Merge JSONL files each in ascending `index` order into `dest` (atomically), one
    line per file in memory; shard k of n holds k, k+n, ..., so this is the round-robin
    interleave. Returns the records written."""
    streams = [((rec["index"], line) for _, rec, line in iter_jsonl(p, raw=True))
               for p in paths]
    n, last = 0, -1
    with atomic_path(dest) as tmp, tmp.open("wb") as f:
        for index, line in heapq.merge(*streams, key=lambda t: t[0]):
            if index <= last:
                raise ValueError(f"{dest}: window {index} twice or out of order in {paths}")
            last = index
            f.write(line if line.endswith(b"\n") else line + b"\n")
            n += 1
    return n


def _merge_shards(out: Path, splits: Sequence[str], n: int) -> list[str]:
    """Assemble every split whose n shards are complete; returns the splits still
    waiting for a shard."""
    pending = []
    for split in splits:
        if (out / f"{split}.jsonl").exists():
            continue
        names = [shard_name(split, (k, n)) for k in range(n)]
        finals = [out / SHARDS_DIR / f"{m}.jsonl" for m in names]
        if not all(p.exists() for p in finals):
            pending.append(split)
            continue
        fails = [p for m in names if (p := out / SHARDS_DIR / f"{m}.failed.jsonl").exists()]
        if fails:  # before the records: the split counts as done once its .jsonl exists
            merge_by_index(fails, out / f"{split}.failed.jsonl")
        merge_by_index(finals, out / f"{split}.jsonl")
        for p in [*finals, *fails]:
            p.unlink()
        (out / f"{split}.jsonl.partial").unlink(missing_ok=True)
    shard_dir = out / SHARDS_DIR
    if not pending and shard_dir.is_dir() and not any(shard_dir.iterdir()):
        shard_dir.rmdir()
    return pending


def _build_meta(out: Path, task, request: dict, splits: Sequence[str], seconds: float,
                shards: int = 1) -> dict:
    counts = {s: count_lines(out / f"{s}.jsonl") for s in splits}
    failed = {s: count_lines(out / f"{s}.failed.jsonl") for s in splits
              if (out / f"{s}.failed.jsonl").exists()}
    return {"name": dataset_name(task.name), "task": task.name, "request": request,
            "counts": counts, "failed": failed, "seconds": round(seconds, 2),
            **({"shards": shards} if shards > 1 else {}), "fields": list(RECORD_FIELDS)}


EXIT_ENDPOINT = 3  # the teacher's endpoint is unreachable or refuses (2: bad arguments)


def _worker(kwargs: dict) -> None:
    cli_logging.setup()
    try:
        build_text_dataset(**kwargs)
    except OpenAIRequestError as e:  # one line per worker, no traceback
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(EXIT_ENDPOINT) from None


def build_text_dataset(*, windows: str | Path, out: str | Path, teacher_name: str = "analytic",
                       teacher_options: dict | None = None, cot: bool = True,
                       limit: int | None = None, splits: Sequence[str] = SPLITS,
                       batch: int = 256, force: bool = False, progress: bool = True,
                       among: dict[str, Sequence[int]] | None = None,
                       shard: Sequence[int] = (0, 1), workers: int = 1) -> dict:
    """Annotate every (or `limit` per split) window of `windows`; returns meta.json.

    `limit` windows are spread evenly over the split, or over `among[split]` (window
    indices, e.g. those another dataset annotated, so that the two can be paired).

    `shard=(k, n)`: this process annotates windows k::n of each split's wanted windows
    into OUT/shards/ (resumable on its own); whichever shard finishes last merges the
    shards into OUT/{split}.jsonl, byte-identical to an unsharded build, and writes
    meta.json. Until then the returned dict has "pending" (splits waiting for a shard).
    `workers=W`: W spawned processes run shards 0..W-1 of W, and this one merges.
    """
    k, n = check_shard(shard)
    if workers > 1 and n > 1:
        raise ValueError("--workers runs shards 0..W-1 of W itself; do not also pass --shard")
    among = {s: sorted(int(i) for i in v) for s, v in (among or {}).items()}
    windows, out = Path(windows), Path(out)
    wmeta = store.load_meta(windows)
    task = store.task_from_meta(wmeta)
    check_replaceable(out)
    # Map context on by default where the windows have a lanelet map (map=False: without).
    options = with_default_map(teacher_name, dict(teacher_options or {}), windows)
    if teacher_name == "openai":  # paid answers are always kept, beside OUT by default
        options.setdefault("cache_path", str(out.with_name(f"{out.name}.answers.jsonl")))
    keep = {OUTPUT_MARKER, FEATURES_DIR}
    cache = options.get("cache_path")
    if cache and Path(cache).resolve().parent == out.resolve():
        keep.add(Path(cache).name)
        mark_output(out)  # before the teacher creates its cache file inside OUT
    teacher_opts = dict(options)
    if cache and n > 1:  # one answer-cache file per shard process (the cache flocks it)
        teacher_opts["cache_path"] = f"{cache}.shard-{k}-of-{n}"
    # With workers this process only names the teacher; each worker makes its own.
    teacher = get_teacher(teacher_name, **(options if workers > 1 else teacher_opts))
    request = {"windows": str(windows.resolve()), "windows_fingerprint":
               windows_fingerprint(windows), "teacher": teacher.name,
               "teacher_version": teacher.version, "teacher_options": recorded_options(options),
               "cot": cot, "limit": limit, "splits": list(splits),
               **({"among": hashlib.sha256(json.dumps(among, sort_keys=True).encode())
                   .hexdigest()[:16]} if among else {})}
    meta_path = out / "meta.json"
    t0 = time.perf_counter()
    with locked_output(out):
        if meta_path.exists() and json.loads(meta_path.read_text()).get("request") == request:
            return json.loads(meta_path.read_text())
        prepare_out(out, request, force, keep)
    if workers > 1:
        job = dict(windows=windows, out=out, teacher_name=teacher_name,
                   teacher_options=teacher_options, cot=cot, limit=limit, splits=tuple(splits),
                   batch=batch, force=False, among=among or None)
        run_workers(_worker, [{**job, "shard": (i, workers), "progress": progress and i == 0}
                              for i in range(workers)])
        n = workers
    else:
        for s in splits:
            build_split(windows=windows, out=out, split=s, task=task, teacher=teacher,
                        cot=cot, limit=limit, batch=batch, progress=progress,
                        among=among.get(s), shard=(k, n))
    with locked_output(out):
        if meta_path.exists():  # another shard merged while this one finished
            return json.loads(meta_path.read_text())
        pending = _merge_shards(out, splits, n) if n > 1 else []
        if pending:
            log.info("%s: shard %d/%d done; %s wait for other shards (the last one to "
                     "finish merges)", out, k, n, ", ".join(pending))
            return {"request": request, "shard": [k, n], "pending": pending}
        meta = _build_meta(out, task, request, splits, time.perf_counter() - t0, shards=n)
        write_json(meta_path, meta)
    return meta


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--windows", type=Path, required=True, action="append",
                   help="prepared windows folder (repeatable with --text-sample: e.g. an "
                        "NGSIM and a highD folder)")
    p.add_argument("--teacher", default="analytic", help="analytic | openai | local")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--no-cot", action="store_true", help="single-turn prompt (CoT ablation)")
    p.add_argument("--limit", type=int, default=None, help="windows per split (spread evenly)")
    p.add_argument("--split", action="append", choices=SPLITS, default=None,
                   help="only these splits (repeatable; default all)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   type=config_loader.option,
                   help="teacher option, e.g. model=gpt-4-turbo max_concurrency=8")
    p.add_argument("--batch", type=int, default=256,
                   help="windows per durable write (one fsync each; default 256): a kill "
                        "loses at most one batch in progress, its answers kept by the "
                        "openai teacher's answer cache")
    p.add_argument("--shard", default="0/1", metavar="K/N",
                   help="annotate windows K::N of each split into OUT/shards/ (resumable); "
                        "the last shard to finish merges OUT/{split}.jsonl (default 0/1)")
    p.add_argument("--workers", type=int, default=1,
                   help="run shards 0..W-1 of W in W processes on this machine and merge "
                        "(also encodes --features with W processes)")
    p.add_argument("--text-sample", default=None, metavar="N|paper",
                   help="instead of every window: N training scenes (plus 10%% as many val) "
                        "for student fine-tuning, spread over recordings and time, into "
                        "their own OUT; 'paper': Highway-Text's 4,327 NGSIM + 2,279 highD "
                        "(give both folders with --windows)")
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
        shard = parse_shard(args.shard)
        if args.workers < 1:
            raise ValueError(f"--workers {args.workers}: must be >= 1")
        if args.batch < 1:
            raise ValueError(f"--batch {args.batch}: must be >= 1")
        if args.text_sample is not None:
            if args.features or shard != (0, 1) or args.workers > 1 or args.limit:
                raise ValueError("--text-sample builds the student's sample on its own: "
                                 "without --features, --shard, --workers or --limit")
            sample = args.text_sample if args.text_sample == "paper" else int(args.text_sample)
            meta = build_text_sample(
                windows=args.windows, out=args.out, sample=sample, teacher_name=args.teacher,
                teacher_options=dict(args.option), cot=not args.no_cot,
                force=args.force, progress=not args.no_progress)
            print(f"{args.out}: {meta['name']} by {meta['request']['teacher']}: "
                  + ", ".join(f"{s} {n}" for s, n in meta["counts"].items())
                  + f" (from {', '.join(f'{s} {n}' for s, n in zip(meta['sources'], meta['sizes'], strict=True))})")  # noqa: E501
            print("label balance of the train sample:\n" + format_balance(meta))
            return
        if len(args.windows) != 1:
            raise ValueError("several --windows folders only with --text-sample")
        meta = build_text_dataset(
            windows=args.windows[0], out=args.out, teacher_name=args.teacher,
            teacher_options=dict(args.option), cot=not args.no_cot,
            limit=args.limit, splits=tuple(args.split or SPLITS), force=args.force,
            progress=not args.no_progress, shard=shard, workers=args.workers,
            batch=args.batch)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
    except (OpenAIRequestError, WorkersFailed) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(EXIT_ENDPOINT if isinstance(e, OpenAIRequestError) else 1) from None
    if "pending" in meta:
        print(f"{args.out}: shard {args.shard} done; {', '.join(meta['pending'])} wait for "
              f"other shards (the last to finish merges)")
        if args.features:
            print(f"features: once merged, run python -m cotdrive_jax.text.features "
                  f"--dataset {args.out} --shard K/N")
        return
    counts = ", ".join(f"{s} {n}" for s, n in meta["counts"].items())
    print(f"{args.out}: {meta['name']} by {meta['request']['teacher']} "
          f"({'CoT' if meta['request']['cot'] else 'no CoT'}): {counts}")
    if args.features:
        paths = encode_dataset(args.out, encoder=args.encoder, pool=args.pool,
                               dtype=args.dtype, progress=not args.no_progress,
                               shard=shard, workers=args.workers)
        print("features: " + ", ".join(f"{s} {p}" for s, p in paths.items()))


if __name__ == "__main__":
    main()
