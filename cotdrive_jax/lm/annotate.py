"""Annotations at inference: the student LM annotates prepared windows (paper Sec. III).

    python -m cotdrive_jax.lm.annotate --student STUDENT --windows DIR --out DIR \
        [--split test] [--limit N] [--batch-size 16] [--max-new-tokens 320] \
        [--dtype auto] [--drop-unparsed] [--features] [--encoder FOLDER] [--force]

STUDENT is an HF folder, a finetune workdir (its `student/` folder), a .gguf file, or
`shipped` (the base SmolLM2, not fine-tuned: a baseline). For every window of the chosen
splits the prompt is `dialogue.student_prompt(facts)` (the user turn the student was
fine-tuned on); greedy decoding with LM-CORE's Generator (KV cache, batched, length
buckets) gives the annotation. OUT gets the text-dataset layout of text.build_dataset:

    OUT/{split}.jsonl        one record per window, in window order: id, index, split,
                             recording, agent_id, frame, t0, label, prompt, steps ({}),
                             annotation, teacher ("student:<model id>"), teacher_version
                             ("student:<model id>+<prompt version>+greedy<max new>"),
                             cot (false: one turn), parsed, new_tokens
    OUT/{split}.failed.jsonl windows whose answer the annotation parser rejects (id,
                             index, error, the generated text)
    OUT/meta.json, build.json, features/  (as build_dataset)

An unparseable answer is still the student's annotation of that window: by default its
record is kept (annotation = the generated text, parsed = false), so the forecaster and
BERTScore see what the student says at deployment; --drop-unparsed leaves it out of the
JSONL (as build_dataset does with teacher failures). Parseable answers are normalised to
one line per field (dialogue.annotation_of). The model id hashes the weight files, so
annotations of another student never mix in.

Resumable like build_dataset: records are appended to OUT/{split}.jsonl.partial (fsync per
chunk of `--chunk` windows); a rerun with the same arguments annotates only what is
missing, other arguments stop with an error unless --force. Then

    python -m cotdrive_jax.text.evaluate --pred OUT --ref TEACHER_TEXT_DIR --split test

scores the student against the teacher (BERTScore).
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
from cotdrive_jax.dtypes import resolve_dtype
from cotdrive_jax.io_utils import OUTPUT_MARKER, check_replaceable, write_json
from cotdrive_jax.lm.generate import Generator
from cotdrive_jax.lm.gguf import resolve_model_folder
from cotdrive_jax.lm.load import load_hf
from cotdrive_jax.lm.tokenizer import eos_ids, load_tokenizer, prompt_ids
from cotdrive_jax.text import dialogue
from cotdrive_jax.text.agreement import spread_indices
from cotdrive_jax.text.annotate_split import dataset_name, window_id, windows_fingerprint
from cotdrive_jax.text.encoder import load_text_encoder
from cotdrive_jax.text.facts import facts_from_split
from cotdrive_jax.text.features import encode_dataset
from cotdrive_jax.text.split_writer import FEATURES_DIR, SplitWriter, prepare_out

log = logging.getLogger(__name__)

FIELDS = ["id", "index", "split", "recording", "agent_id", "frame", "t0", "label", "prompt",
          "steps", "annotation", "teacher", "teacher_version", "cot", "parsed", "new_tokens"]


def student_folder(spec: str | Path | None) -> Path:
    """The HF folder a --student argument names."""

    if spec in (None, "", "shipped"):
        return resolve_model_folder(None)
    path = Path(spec)
    if path.is_dir() and (path / "student").is_dir() and not any(
            path.glob("model*.safetensors")):
        return path / "student"  # a finetune workdir
    if not path.exists():
        raise FileNotFoundError(f"{path}: no student (an HF folder, a finetune workdir, a "
                                f".gguf file or 'shipped')")
    return resolve_model_folder(path)


def model_id(folder: Path) -> str:
    """<name>@<hash of config.json and the weight files>."""
    h = hashlib.sha256()
    files = sorted(p for p in folder.iterdir() if p.name == "config.json"
                   or p.suffix in (".safetensors", ".bin"))
    if not files:
        raise FileNotFoundError(f"{folder}: no config.json / weight files")
    for p in files:
        h.update(p.name.encode())
        with p.open("rb") as f:
            while block := f.read(1 << 24):
                h.update(block)
    name = folder.parent.name if folder.name == "student" else folder.name
    return f"{name}@{h.hexdigest()[:12]}"


class StudentAnnotator:
    """Greedy annotations of scene facts by a student LM (batched, KV-cached)."""

    def __init__(self, folder: str | Path, *, dtype: str = "auto", batch_size: int = 16,
                 max_new_tokens: int = 320, progress: bool = False, weights: str = "float"):

        self.folder = Path(folder)
        self.model_id = model_id(self.folder)
        dtype = resolve_dtype(dtype, what="student LM")
        model, cfg = load_hf(self.folder, dtype=dtype)
        self.tokenizer = load_tokenizer(self.folder)
        self.generator = Generator(model, pad_id=self.tokenizer.pad_token_id,
                                   eos_ids=eos_ids(self.tokenizer, cfg), dtype=dtype,
                                   batch_size=batch_size, weights=weights)
        self.max_new_tokens = int(max_new_tokens)
        self.progress = progress  # a decode-step bar per batch (a batch takes minutes)
        self.settings = {"dtype": dtype, "max_new_tokens": self.max_new_tokens,
                         "decoding": "greedy"}
        # int8 weights give (slightly) different text: their own cache key (float keeps
        # the key it always had)
        quant = ""
        if self.generator.weights != "float":
            self.settings["weights"] = self.generator.weights
            quant = f"+{self.generator.weights}"
        self.version = (f"student:{self.model_id}+{dialogue.prompts().version}"
                        f"+greedy{self.max_new_tokens}{quant}")

    def generate(self, prompts: Sequence[str]) -> tuple[list[str], list[int]]:
        """(texts, new-token counts) of the student's replies to these user prompts."""

        ids = [prompt_ids(self.tokenizer, p) for p in prompts]
        out = self.generator.generate(ids, max_new_tokens=self.max_new_tokens,
                                      progress=self.progress)
        texts = [self.tokenizer.decode(o, skip_special_tokens=True).strip() for o in out]
        return texts, [len(o) for o in out]


def parse_reply(text: str, facts) -> tuple[str, str | None]:
    """(annotation, error): the normalised annotation, or the raw text and why it failed."""
    try:
        dialogue.parse_annotation(text, horizons=facts.horizons_s)
        return dialogue.annotation_of(text, cot=False), None
    except dialogue.SectionError as e:
        return text, f"{type(e).__name__}: {e}"


def _record(arrays, i: int, split: str, prompt: str, annotation: str, annotator,
            parsed: bool, new_tokens: int) -> dict:
    return {
        "id": window_id(arrays, i), "index": int(i), "split": split,
        "recording": int(arrays["recording"][i]), "agent_id": int(arrays["agent_id"][i]),
        "frame": int(arrays["frame"][i]), "t0": float(arrays["t0"][i]),
        "label": {"lateral": LATERAL[int(arrays["lat"][i])],
                  "longitudinal": LONGITUDINAL[int(arrays["lon"][i])]},
        "prompt": prompt, "steps": {}, "annotation": annotation,
        "teacher": f"student:{annotator.model_id}",
        "teacher_version": annotator.version, "cot": False, "parsed": parsed,
        "new_tokens": int(new_tokens),
    }


def _annotate_split(*, windows: Path, out: Path, split: str, task, annotator, limit,
                    among: Sequence[int] | None, chunk: int, drop_unparsed: bool,
                    progress: bool) -> dict:
    writer = SplitWriter(out, split, failures_are_records=not drop_unparsed)
    if (finished := writer.finished()) is not None:
        return {"records": finished.records, "failed": finished.failed, "generated": 0}
    arrays = store.load_split(windows, split)
    new_tokens = 0

    def annotate(idx: np.ndarray) -> tuple[list[dict], list[dict]]:
        nonlocal new_tokens
        facts = facts_from_split(arrays, task, idx)
        prompts = [dialogue.student_prompt(f) for f in facts]
        texts, counts = annotator.generate(prompts)
        records, fails = [], []
        for i, f, prompt, text, n in zip(idx, facts, prompts, texts, counts, strict=True):
            annotation, error = parse_reply(text, f)
            if error is not None:
                fails.append({"id": window_id(arrays, int(i)), "index": int(i),
                              "split": split, "error": error, "generated": text})
            if error is None or not drop_unparsed:
                records.append(_record(arrays, int(i), split, prompt, annotation,
                                       annotator, error is None, n))
        new_tokens += sum(counts)
        return records, fails

    pool = np.arange(len(arrays["lat"])) if among is None else np.asarray(among, np.int64)
    if len(pool) and (pool.min() < 0 or pool.max() >= len(arrays["lat"])):
        raise ValueError(f"{windows}: {split} has {len(arrays['lat'])} windows; `among` "
                         f"names window {int(pool.max())}")
    counts = writer.write(pool[spread_indices(len(pool), limit)], annotate, chunk=chunk,
                          desc=f"student {split}", progress=progress)
    return {"records": counts.records, "failed": counts.failed,
            "generated": counts.annotated, "new_tokens": new_tokens}


def annotate_windows(*, student: str | Path | None, windows: str | Path, out: str | Path,
                     splits: Sequence[str] = ("test",), limit: int | None = None,
                     batch_size: int = 16, max_new_tokens: int = 320,
                     dtype: str = "auto", weights: str = "float", chunk: int = 64,
                     drop_unparsed: bool = False,
                     force: bool = False, progress: bool = True, annotator=None,
                     among: dict[str, Sequence[int]] | None = None) -> dict:
    """Annotate the windows' splits with the student; returns meta.json.

    `limit` windows per split are spread evenly over the split, or over `among[split]`
    (window indices, e.g. those a teacher annotated, so both describe the same windows)."""
    among = {k: sorted(int(i) for i in v) for k, v in (among or {}).items()}
    windows, out = Path(windows), Path(out)
    wmeta = store.load_meta(windows)
    task = store.task_from_meta(wmeta)
    check_replaceable(out)
    t_load = time.perf_counter()
    if annotator is None:
        annotator = StudentAnnotator(student_folder(student), dtype=dtype,
                                     batch_size=batch_size, max_new_tokens=max_new_tokens,
                                     progress=progress, weights=weights)
    load_s = time.perf_counter() - t_load
    request = {"windows": str(windows.resolve()), "windows_fingerprint":
               windows_fingerprint(windows), "teacher": f"student:{annotator.model_id}",
               "teacher_version": annotator.version, "settings": annotator.settings,
               "limit": limit, "splits": list(splits), "drop_unparsed": drop_unparsed,
               **({"among": hashlib.sha256(json.dumps(among, sort_keys=True).encode())
                   .hexdigest()[:16]} if among else {})}
    meta_path = out / "meta.json"
    if meta_path.exists() and json.loads(meta_path.read_text()).get("request") == request:
        return json.loads(meta_path.read_text())
    prepare_out(out, request, force, {OUTPUT_MARKER, FEATURES_DIR})
    t0 = time.perf_counter()
    stats = {s: _annotate_split(windows=windows, out=out, split=s, task=task,
                                annotator=annotator, limit=limit, among=among.get(s),
                                chunk=chunk,
                                drop_unparsed=drop_unparsed, progress=progress)
             for s in splits}
    seconds = time.perf_counter() - t0
    generated = sum(s["generated"] for s in stats.values())
    meta = {"name": f"{dataset_name(task.name)} (student)", "task": task.name,
            "request": request, "student": str(getattr(annotator, "folder", "")),
            "counts": {s: v["records"] for s, v in stats.items()},
            "failed": {s: v["failed"] for s, v in stats.items() if v["failed"]},
            "seconds": round(seconds, 2), "load_seconds": round(load_s, 2),
            "annotations_per_s": round(generated / seconds, 3) if generated else None,
            "new_tokens": sum(s.get("new_tokens", 0) for s in stats.values()),
            "fields": FIELDS}
    write_json(meta_path, meta)
    return meta


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--student", required=True,
                   help="HF folder, finetune workdir, .gguf file, or 'shipped'")
    p.add_argument("--windows", type=Path, required=True, help="prepared windows folder")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--split", action="append", choices=SPLITS, default=None,
                   help="splits to annotate (repeatable; default test)")
    p.add_argument("--limit", type=int, default=None, help="windows per split (spread evenly)")
    p.add_argument("--batch-size", type=int, default=16, help="rows per generate batch")
    p.add_argument("--max-new-tokens", type=int, default=320)
    p.add_argument("--dtype", default="auto", choices=DTYPE_CHOICES,
                   help="student compute dtype (auto: bf16 where the machine has native bf16)")
    p.add_argument("--weights", default="float", choices=("float", "int8"),
                   help="int8: int8 weight-only matrices (cotdrive_jax.lm.int8), ~2x faster "
                        "decoding on an AVX2 CPU")
    p.add_argument("--chunk", type=int, default=64, help="windows per durable append")
    p.add_argument("--drop-unparsed", action="store_true",
                   help="leave answers the parser rejects out of the JSONL")
    p.add_argument("--features", action="store_true",
                   help="also cache text-encoder features of the annotations")
    p.add_argument("--encoder", default=None, help="HF folder (default: shipped MiniLM)")
    p.add_argument("--pool", default="max", choices=("max", "mean"))
    p.add_argument("--force", action="store_true", help="start over if OUT differs")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    cli_logging.setup()
    try:
        meta = annotate_windows(
            student=args.student, windows=args.windows, out=args.out,
            splits=tuple(args.split or ("test",)), limit=args.limit,
            batch_size=args.batch_size, max_new_tokens=args.max_new_tokens, dtype=args.dtype,
            weights=args.weights, chunk=args.chunk, drop_unparsed=args.drop_unparsed,
            force=args.force, progress=not args.no_progress)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
    counts = ", ".join(f"{s} {n}" for s, n in meta["counts"].items())
    failed = ", ".join(f"{s} {n}" for s, n in meta["failed"].items()) or "none"
    print(f"{args.out}: {meta['name']} by {meta['request']['teacher_version']}: {counts} "
          f"(unparsed: {failed}; {meta['annotations_per_s']} annotations/s)")
    if args.features:

        encoder = load_text_encoder(args.encoder, pool=args.pool)
        paths = encode_dataset(args.out, encoder=encoder, pool=args.pool,
                               splits=tuple(args.split or ("test",)),
                               progress=not args.no_progress)
        print("features: " + ", ".join(f"{s} {p}" for s, p in paths.items()))


if __name__ == "__main__":
    main()
