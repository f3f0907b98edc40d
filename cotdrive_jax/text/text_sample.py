"""The student's fine-tuning sample: N training scenes spread over recordings and time.

    meta = build_text_sample(windows=[NGSIM_DIR, HIGHD_DIR], out=OUT, sample="paper")

`build_dataset --text-sample N|paper` runs it: OUT/train.jsonl holds the sample
(`sample_sizes` per windows folder, each spread over recordings and time by
`sample_indices`), OUT/val.jsonl 10% as many from the val splits (lm.finetune's
validation), in build_dataset's record format plus "source"; the label balance of
sample and split is in OUT/meta.json ("balance"). "paper" is Highway-Text's 4,327
NGSIM + 2,279 highD scenes.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cotdrive_jax.data import store
from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL
from cotdrive_jax.io_utils import (
    OUTPUT_MARKER,
    atomic_path,
    check_replaceable,
    write_json,
)
from cotdrive_jax.text.agreement import spread_indices
from cotdrive_jax.text.annotate_split import (
    RECORD_FIELDS,
    build_split,
    dataset_name,
    locked_output,
    recorded_options,
    windows_fingerprint,
)
from cotdrive_jax.text.jsonl import count_lines
from cotdrive_jax.text.split_writer import FEATURES_DIR, prepare_out
from cotdrive_jax.text.teachers import get_teacher

log = logging.getLogger(__name__)

PAPER_SAMPLE = {"ngsim": 4327, "highd": 2279}  # Highway-Text: 6,606 scenes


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
               "teacher_options": recorded_options(options), "cot": cot}
    meta_path = out / "meta.json"
    t0 = time.perf_counter()
    with locked_output(out):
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
            build_split(windows=w, out=out, split=split, task=store.task_from_meta(metas[i]),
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
