"""The GPU bench's result file: its sections, the rows built from them, the GPU targets.

Every stage process merges its section into the JSON with `update` (atomically, rows
rebuilt), so a stage cut off by run.sh's timeout leaves what it had measured.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from cotdrive_jax.io_utils import write_json

STAGES = ("forecaster", "text_encoder", "student")
DTYPES = ("float32", "bfloat16")
TAG = {"float32": "fp32", "bfloat16": "bf16"}
NO_GPU = 3  # exit status: no GPU visible (run.sh stops there)
# GPU targets (issue 18) and the paper's numbers, in the units of the rows (ms).
INFER_TARGET_MS, INFER_PAPER = 20.0, "290 ms on an A40"
STUDENT_TARGET_MS, STUDENT_PAPER = 170.0, "170 ms for 16 scenes"


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def load(out: Path) -> dict:
    return json.loads(out.read_text()) if out.is_file() else {}


def update(out: Path, **sections) -> dict:
    """Merge `sections` into the result file, rebuild its rows, write it atomically."""
    d = load(out)
    for key, value in sections.items():
        if key == "stage":  # (name, {status fields})
            name, fields = value
            d.setdefault("stages", {}).setdefault(name, {}).update(fields)
        else:
            d[key] = value
    d["rows"] = rows(d)
    write_json(out, d)
    return d


def rows(d: dict) -> list[dict]:
    """The table: {name, value, unit, target: None (bench/readme_table's ">=" column),
    target_max (a GPU target: at most), paper}. Only measured values appear."""
    out = []

    def add(name, value, unit, target_max=None, paper=None):
        if isinstance(value, int | float):
            out.append({"name": name, "value": float(value), "unit": unit, "target": None,
                        "target_max": target_max, "paper": paper})

    f = d.get("forecaster", {})
    size = f.get("model", "")
    for dtype in DTYPES:
        m = f.get(dtype) or {}
        tag = f"{TAG[dtype]}, {size}" if size else TAG[dtype]
        add(f"forecaster train, batch {f.get('train_batch', 64)} ({tag})",
            m.get("train_samples_s"), "samples/s")
        add(f"forecaster inference, {f.get('infer_batches', 10)} x {f.get('infer_batch', 128)}"
            f" windows ({tag})", _ms(m.get("infer_s")), "ms", INFER_TARGET_MS, INFER_PAPER)
        add(f"forecaster compile, train step + forward ({tag})",
            _sum(m.get("compile_train_s"), m.get("compile_infer_s")), "s")
    t = d.get("text_encoder", {})
    for dtype in DTYPES:
        m = t.get(dtype) or {}
        add(f"text encoder, {t.get('texts', '?')} annotations at batch {t.get('batch', '?')}, "
            f"tokenizer included ({TAG[dtype]}, {t.get('model', '')})", m.get("texts_s"),
            "texts/s")
    s = d.get("student", {})
    for dtype in DTYPES:
        m = s.get(dtype) or {}
        n, k = s.get("annotations", "?"), s.get("new_tokens_per_annotation", "?")
        add(f"student, {n} annotations at batch {n}, {k} new tokens each, warm "
            f"({TAG[dtype]}, {s.get('model', '')})", _ms(m.get("annotations_s")), "ms",
            STUDENT_TARGET_MS if n == 16 else None, STUDENT_PAPER if n == 16 else None)
        add(f"  of which prefill ({TAG[dtype]})", _ms(m.get("prefill_s")), "ms")
        add(f"  compile, first call minus warm call ({TAG[dtype]})", m.get("compile_s"), "s")
    return out


def _ms(seconds):
    return None if seconds is None else seconds * 1e3


def _sum(*xs):
    return None if any(x is None for x in xs) else sum(xs)
