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
import contextlib
import hashlib
import heapq
import json
import logging
import multiprocessing
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cotdrive_jax import cli_logging, config_loader
from cotdrive_jax.data import store
from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL, SPLITS
from cotdrive_jax.dtypes import CHOICES as DTYPE_CHOICES
from cotdrive_jax.io_utils import (
    OUTPUT_MARKER,
    atomic_path,
    check_replaceable,
    mark_output,
    write_json,
)
from cotdrive_jax.text import dialogue
from cotdrive_jax.text.agreement import spread_indices
from cotdrive_jax.text.facts import facts_from_split
from cotdrive_jax.text.jsonl import count_lines, iter_jsonl
from cotdrive_jax.text.split_writer import FEATURES_DIR, SplitWriter, prepare_out
from cotdrive_jax.text.teachers import get_teacher
from cotdrive_jax.text.teachers.analytic import with_default_map
from cotdrive_jax.text.teachers.openai_chat import OpenAIRequestError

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
    writer = SplitWriter(folder, split, name=name or _shard_name(split, shard))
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
PAPER_SAMPLE = {"ngsim": 4327, "highd": 2279}  # Highway-Text: 6,606 scenes


def parse_shard(text: str) -> tuple[int, int]:
    """"K/N" -> (K, N) with 0 <= K < N."""
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard expects K/N (e.g. 0/4), got {text!r}") from None
    return _check_shard((k, n))


def _check_shard(shard: Sequence[int]) -> tuple[int, int]:
    k, n = (int(x) for x in shard)
    if n < 1 or not 0 <= k < n:
        raise ValueError(f"shard {k}/{n}: need 0 <= K < N")
    return k, n


def _shard_name(split: str, shard: tuple[int, int]) -> str:
    k, n = shard
    return split if n == 1 else f"{split}.{k}-of-{n}"


@contextlib.contextmanager
def _locked(out: Path):
    """An exclusive flock on OUT's marker: shard processes starting or merging at once
    (on one machine, or a shared file system with flock) take turns."""
    import fcntl

    check_replaceable(out)
    mark_output(out)
    with (out / OUTPUT_MARKER).open("a") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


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
        names = [_shard_name(split, (k, n)) for k in range(n)]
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


RECORD_FIELDS = ("id", "index", "split", "recording", "agent_id", "frame", "t0", "label",
                 "prompt", "steps", "annotation", "teacher", "teacher_version", "cot")


EXIT_ENDPOINT = 3  # the teacher's endpoint is unreachable or refuses (2: bad arguments)


class WorkersFailed(RuntimeError):
    """A worker process exited non-zero (its own error went to stderr first)."""


def _worker(kwargs: dict) -> None:
    cli_logging.setup()
    try:
        build_text_dataset(**kwargs)
    except OpenAIRequestError as e:  # one line per worker, no traceback
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(EXIT_ENDPOINT) from None


def run_workers(target, jobs: Sequence[dict]) -> None:
    """Run target(job) for each job in its own spawned process; raise if any fails."""
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=target, args=(job,), name=f"shard-{i}")
             for i, job in enumerate(jobs)]
    try:
        for p in procs:
            p.start()
        for p in procs:
            p.join()
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
                p.join()
    bad = [f"{p.name} (exit {p.exitcode})" for p in procs if p.exitcode != 0]
    if bad:
        raise WorkersFailed(f"worker processes failed: {', '.join(bad)}; rerun to resume "
                           f"(finished work is kept)")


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
    k, n = _check_shard(shard)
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
               "teacher_version": teacher.version, "teacher_options": _recorded(options),
               "cot": cot, "limit": limit, "splits": list(splits),
               **({"among": hashlib.sha256(json.dumps(among, sort_keys=True).encode())
                   .hexdigest()[:16]} if among else {})}
    meta_path = out / "meta.json"
    t0 = time.perf_counter()
    with _locked(out):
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
            _build_split(windows=windows, out=out, split=s, task=task, teacher=teacher,
                         cot=cot, limit=limit, batch=batch, progress=progress,
                         among=among.get(s), shard=(k, n))
    with _locked(out):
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


def sample_indices(arrays: dict[str, np.ndarray], n: int) -> np.ndarray:
    """`n` windows of a split spread evenly over its recordings and, within each, over
    time: windows ordered by (recording, frame, agent), then spread_indices of that order
    (as --limit spreads over window order); ascending window indices, deterministic."""
    order = np.lexsort((np.asarray(arrays["agent_id"]), np.asarray(arrays["frame"]),
                        np.asarray(arrays["recording"])))
    return np.sort(order[spread_indices(len(order), n)]) if n > 0 else np.zeros(0, np.int64)


def sample_sizes(sample: int | str, sources: Sequence[str], train_counts: Sequence[int]
                 ) -> list[int]:
    """Training scenes to take from each windows folder.

    "paper": Highway-Text's 6,606 = 4,327 NGSIM + 2,279 highD, by each folder's source
    (with two folders of other sources: the first gets 4,327, the second 2,279). A number
    N from one folder is N; from several, N split in proportion to their train windows."""
    if sample == "paper":
        if all(s in PAPER_SAMPLE for s in sources) and len(set(sources)) == len(sources):
            return [PAPER_SAMPLE[s] for s in sources]
        if len(sources) == 2:
            log.warning("--text-sample paper: sources %s are not ngsim and highd; the first "
                        "folder gets the NGSIM share (4,327), the second highD's (2,279)",
                        list(sources))
            return [PAPER_SAMPLE["ngsim"], PAPER_SAMPLE["highd"]]
        raise ValueError(f"--text-sample paper needs ngsim and/or highd windows (got "
                         f"sources {list(sources)}); pass a number instead")
    n = int(sample)
    if n < 1:
        raise ValueError(f"--text-sample {n}: must be >= 1")
    if len(sources) == 1:
        return [n]
    total = sum(train_counts)
    raw = [n * c / total for c in train_counts]
    sizes = [int(x) for x in raw]
    for i in sorted(range(len(raw)), key=lambda i: sizes[i] - raw[i])[:n - sum(sizes)]:
        sizes[i] += 1  # largest remainders
    return sizes


def _balance(labels: np.ndarray, classes: Sequence[str]) -> dict[str, float]:
    counts = np.bincount(np.asarray(labels, np.int64), minlength=len(classes))
    return {c: round(float(x) / max(1, counts.sum()), 4) for c, x in zip(classes, counts,
                                                                          strict=True)}


def build_text_sample(*, windows: Sequence[str | Path], out: str | Path,
                      sample: int | str = "paper", teacher_name: str = "analytic",
                      teacher_options: dict | None = None, cot: bool = True,
                      val_fraction: float = 0.1, batch: int = 256, force: bool = False,
                      progress: bool = True) -> dict:
    """A sample of training scenes for the student's fine-tuning (lm.finetune), in its
    own folder OUT: train.jsonl (the sample: sample_sizes per windows folder, each spread
    over recordings and time by sample_indices) and val.jsonl (val_fraction as many from
    the val splits, for finetune's validation), in build_dataset's record format plus
    "source" (the windows folder's source). Resumable like build_text_dataset; the label
    balance of sample and split is in meta.json ("balance")."""
    folders = [Path(w) for w in windows]
    out = Path(out)
    metas = [store.load_meta(w) for w in folders]
    tasks = {store.task_from_meta(m).name for m in metas}
    if len(tasks) != 1:
        raise ValueError(f"--windows folders of different tasks {sorted(tasks)}")
    task = store.task_from_meta(metas[0])
    sources = [str(m.get("source", f.name)) for m, f in zip(metas, folders, strict=True)]
    train_sizes = [len(store.load_split(w, "train")["lat"]) for w in folders]
    sizes = sample_sizes(sample, sources, train_sizes)
    check_replaceable(out)
    options = dict(teacher_options or {})
    if teacher_name == "openai":
        options.setdefault("cache_path", str(out.with_name(f"{out.name}.answers.jsonl")))
    teacher = get_teacher(teacher_name, **options)
    request = {"kind": "text_sample", "sample": sample, "sizes": sizes,
               "val_fraction": val_fraction,
               "windows": [str(w.resolve()) for w in folders],
               "windows_fingerprint": [windows_fingerprint(w) for w in folders],
               "teacher": teacher.name, "teacher_version": teacher.version,
               "teacher_options": _recorded(options), "cot": cot}
    meta_path = out / "meta.json"
    t0 = time.perf_counter()
    with _locked(out):
        if meta_path.exists() and json.loads(meta_path.read_text()).get("request") == request:
            return json.loads(meta_path.read_text())
        keep = {OUTPUT_MARKER, FEATURES_DIR}
        if options.get("cache_path") and Path(options["cache_path"]).resolve().parent == \
                out.resolve():
            keep.add(Path(options["cache_path"]).name)
        prepare_out(out, request, force, keep)
    parts_dir = out / "parts"
    counts, balance, parts, mix = {}, {}, {}, []
    for split in ("train", "val"):
        names = []
        for i, (w, src, size) in enumerate(zip(folders, sources, sizes, strict=True)):
            if not store.has_split(w, split):
                continue
            want = size if split == "train" else (max(1, round(size * val_fraction))
                                                  if size else 0)
            arrays = store.load_split(w, split)
            among = sample_indices(arrays, want)
            name = f"{split}.{i}"
            _build_split(windows=w, out=out, split=split, task=store.task_from_meta(metas[i]),
                         teacher=teacher, cot=cot,
                         limit=None, batch=batch, progress=progress, among=among, name=name,
                         folder=parts_dir, extra={"source": src})
            names.append(name)
            if split == "train":
                mix.append({key: arrays[key][among] for key in ("lat", "lon")})
                label = src if sources.count(src) == 1 else f"{src}[{i}]"
                balance[label] = {
                    d: {"sample": _balance(arrays[key][among], classes),
                        "split": _balance(arrays[key], classes)}
                    for d, key, classes in (("lateral", "lat", LATERAL),
                                            ("longitudinal", "lon", LONGITUDINAL))}
        parts[split] = names
    for split, names in parts.items():  # the parts, folder after folder
        final = out / f"{split}.jsonl"
        with atomic_path(final) as tmp, tmp.open("wb") as f:
            for name in names:
                with (parts_dir / f"{name}.jsonl").open("rb") as src_file:
                    while block := src_file.read(1 << 20):
                        f.write(block)
        fails = [p for m in names if (p := parts_dir / f"{m}.failed.jsonl").exists()]
        if fails:
            with atomic_path(out / f"{split}.failed.jsonl") as tmp, tmp.open("wb") as f:
                for p in fails:
                    f.write(p.read_bytes())
        counts[split] = count_lines(final)
    shutil.rmtree(parts_dir, ignore_errors=True)  # assembled; meta.json marks it done
    if len(folders) > 1 and mix:  # the mix as a whole
        balance["all"] = {d: {"sample": _balance(np.concatenate([m[key] for m in mix]),
                                                 classes)}
                          for d, key, classes in (("lateral", "lat", LATERAL),
                                                  ("longitudinal", "lon", LONGITUDINAL))}
    meta = {"name": f"{dataset_name(task.name)} sample", "task": task.name, "kind":
            "text_sample", "request": request, "sources": sources, "sizes": sizes,
            "counts": counts, "balance": balance,
            "failed": {s: count_lines(out / f"{s}.failed.jsonl") for s in parts
                       if (out / f"{s}.failed.jsonl").exists()},
            "seconds": round(time.perf_counter() - t0, 2),
            "fields": [*RECORD_FIELDS, "source"]}
    write_json(meta_path, meta)
    return meta


def format_balance(meta: dict) -> str:
    lines = []
    for src, dirs in meta["balance"].items():
        for d, b in dirs.items():
            sample = ", ".join(f"{c} {v:.1%}" for c, v in b["sample"].items())
            split = (" (train split: " + ", ".join(f"{c} {v:.1%}" for c, v in
                                                  b["split"].items()) + ")"
                     if "split" in b else "")
            lines.append(f"  {src} {d}: {sample}{split}")
    return "\n".join(lines)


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
        from cotdrive_jax.text.features import encode_dataset

        paths = encode_dataset(args.out, encoder=args.encoder, pool=args.pool,
                               dtype=args.dtype, progress=not args.no_progress,
                               shard=shard, workers=args.workers)
        print("features: " + ", ".join(f"{s} {p}" for s, p in paths.items()))


if __name__ == "__main__":
    main()
