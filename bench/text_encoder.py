"""Text-encoder throughput: our Flax MiniLM vs transformers' PyTorch BertModel, same weights.

    python bench/text_encoder.py [--windows DIR] [--texts 256] [--batch 64] [--repeats 3]
        [--out bench/results/text_encoder.json]

Measures, in one run:
- the analytic teacher: scene facts/s and annotations/s (facts -> four-step dialogue ->
  annotation) on `--texts` windows spread over a test split: `--windows` (a prepared
  windows folder) or, by default, windows cut from a fresh 3-minute SUMO highway run;
- those annotations (the realistic F_s inputs) encoded by the shipped MiniLM-L6 at batch
  64: ours (jitted, warm; fp32 and bf16) in this process, transformers' BertModel in
  subprocesses with OMP_WAIT_POLICY=PASSIVE at 2 threads and at 1 thread (docs/design.md 9.2:
  never only torch's spin-waiting default), fp32 and bf16 autocast. Both sides get the
  same texts in the same length-sorted batches of 64; torch pads each batch to its longest
  text (its best case), ours to the next 16-token bucket. Sentences/s include tokenization
  on both sides (ours: `tokenizers` on the folder's tokenizer.json; torch: AutoTokenizer,
  the same Rust tokenizer); tokenizer-only rates are reported separately. Rates are the
  median of `--repeats` passes over all texts after one warm-up pass;
- compile time per length bucket (first call minus a warm call, batch 64), the max abs
  difference of our last hidden states from torch's on a padded batch, and the bf16
  features' worst cosine similarity to fp32.
Prints a table and writes JSON (atomically). Target: >= 1.5x torch's sentences/s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import print_rows  # noqa: E402

from cotdrive_jax.data import simulate, store  # noqa: E402
from cotdrive_jax.data.tasks import get_task  # noqa: E402
from cotdrive_jax.data.windows import make_windows, split_windows  # noqa: E402
from cotdrive_jax.io_utils import write_json  # noqa: E402
from cotdrive_jax.text.facts import facts_from_split  # noqa: E402
from cotdrive_jax.text.teachers import get_teacher  # noqa: E402

TORCH_SETTINGS = (2, 1)  # threads, each with OMP_WAIT_POLICY=PASSIVE
TARGET = 1.5


# ----------------------------------------------------------------------------- texts
def load_windows(args):
    if args.windows:
        arrays = store.load_split(args.windows, "test")
        return arrays, store.task_from_meta(store.load_meta(args.windows)), str(args.windows)

    task = get_task("highway")
    table = simulate.simulate_highway(args.sim_minutes, seed=0, progress=False)
    arrays = split_windows(make_windows(table, task, seed=0))["test"]
    return arrays, task, f"SUMO highway {args.sim_minutes:g} min, seed 0 (test split)"


def teacher_texts(args, rows, notes):
    """Analytic-teacher annotations of real windows (and the teacher's own rates)."""
    try:
        get_teacher("analytic")
    except ImportError as e:  # the teacher is another part of the package
        notes.append(f"analytic teacher unavailable ({e}); synthetic sentences encoded")
        return synthetic_texts(args.texts), "synthetic"
    arrays, task, source = load_windows(args)
    n = len(arrays["lat"])
    idx = np.unique(np.linspace(0, n - 1, min(args.texts, n)).round().astype(np.int64))
    t = time.perf_counter()
    facts = facts_from_split(arrays, task, idx)
    facts_s = time.perf_counter() - t
    teacher = get_teacher("analytic")
    t = time.perf_counter()
    results = dict(teacher.annotate_many(facts, cot=True))
    ann_s = time.perf_counter() - t
    rows.append((f"analytic teacher: scene facts of {len(idx)} windows", len(idx) / facts_s,
                 "windows/s", None))
    rows.append(("analytic teacher: annotations (four-step CoT dialogue, one process)",
                 len(idx) / ann_s, "annotations/s", None))
    rows.append(("  same, facts included", len(idx) / (facts_s + ann_s), "annotations/s",
                 None))
    return [results[i].annotation for i in range(len(idx))], source


def synthetic_texts(n: int) -> list[str]:
    rng = np.random.default_rng(0)
    words = ("the target car keeps its lane at m/s while a truck ahead brakes and the gap "
             "closes time to collision is s so risk is high left neighbour accelerates "
             "merge yield lateral longitudinal decelerate summary future").split()
    return [" ".join(rng.choice(words, rng.integers(90, 120))) + f" {rng.integers(1, 99)} m"
            for _ in range(n)]


# ------------------------------------------------------------------------------- Flax
def rate(fn, n_items: int, repeats: int) -> float:
    fn()  # warm-up: compilation, first-touch of buffers
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return n_items / float(np.median(times))


def compile_times(enc, lengths: list[int], batch: int) -> dict[int, float]:
    """Seconds to compile each bucket the texts use: first call minus a warm call."""
    out = {}
    for length in sorted({enc.bucket(n) for n in lengths}):
        ids, mask = enc.pad([[0] * length] * batch, rows=batch, length=length)
        t = time.perf_counter()
        np.asarray(enc._pooled(enc._state, ids, mask))
        first = time.perf_counter() - t
        t = time.perf_counter()
        np.asarray(enc._pooled(enc._state, ids, mask))
        out[length] = first - (time.perf_counter() - t)
    return out


def flax_section(texts, args):
    # why: the encoder loads JAX (the torch side's process never imports it)
    from cotdrive_jax.text.encoder import load_text_encoder

    res = {}
    for dtype in ("float32", "bfloat16"):
        enc = load_text_encoder(dtype=dtype)
        ids = enc.tokenize(texts)
        lengths = [len(s) for s in ids]
        compiled = compile_times(enc, lengths, args.batch)
        res[dtype] = {
            "encoder": enc,
            "compile_s": compiled,
            "sent_s": rate(lambda e=enc: e.encode(texts, batch_size=args.batch), len(texts),
                           args.repeats),
            "features": enc.encode(texts, batch_size=args.batch),
            "traces": {f"{k[1]}x{k[2]}": v for k, v in enc.traces.items()},
        }
        res["tokens"] = lengths
        res["tokenize_s"] = rate(lambda e=enc: e.tokenize(texts), len(texts), args.repeats)
    return res


# ------------------------------------------------------------------------------ torch
def torch_worker(payload: Path, out: Path) -> None:
    """Runs in a subprocess whose OMP_* environment was set before torch was imported."""
    # why: torch loads only in the torch side's process (never beside JAX)
    import torch
    from transformers import AutoTokenizer, BertModel

    job = json.loads(payload.read_text())
    threads, texts, batch, repeats = job["threads"], job["texts"], job["batch"], job["repeats"]
    torch.set_num_threads(threads)
    tok = AutoTokenizer.from_pretrained(job["folder"], local_files_only=True)
    model = BertModel.from_pretrained(job["folder"]).eval()
    chunks = [texts[i: i + batch] for i in range(0, len(texts), batch)]

    def run(autocast: bool):
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16,
                                                    enabled=autocast):
            for chunk in chunks:
                model(**tok(chunk, padding=True, return_tensors="pt"))

    result = {
        "threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "torch": torch.__version__,
        "tokenize_s": rate(lambda: [tok(c, padding=True, return_tensors="pt")
                                    for c in chunks], len(texts), repeats),
        "fp32_sent_s": rate(lambda: run(False), len(texts), repeats),
        "bf16_sent_s": rate(lambda: run(True), len(texts), repeats),
    }
    first = tok(chunks[0], padding=True, return_tensors="pt")
    with torch.inference_mode():
        hidden = model(**first).last_hidden_state.numpy()
    np.savez(out.with_suffix(".npz"), input_ids=first["input_ids"].numpy(),
             attention_mask=first["attention_mask"].numpy(), hidden=hidden)
    out.write_text(json.dumps(result))


def run_torch(threads: int, texts, folder: Path, args, work: Path) -> dict:
    payload = work / f"torch{threads}.in.json"
    out = work / f"torch{threads}.out.json"
    payload.write_text(json.dumps({"threads": threads, "texts": texts, "batch": args.batch,
                                   "repeats": args.repeats, "folder": str(folder)}))
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": str(threads),
           "MKL_NUM_THREADS": str(threads), "HF_HUB_OFFLINE": "1",
           "TOKENIZERS_PARALLELISM": "false" if threads == 1 else "true"}
    subprocess.run([sys.executable, __file__, "--torch-worker", str(payload), str(out)],
                   check=True, env=env)
    return {**json.loads(out.read_text()), "batch0": dict(np.load(out.with_suffix(".npz")))}


# ------------------------------------------------------------------------------- main
def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--windows", type=Path, default=None,
                   help="prepared windows folder (default: simulate --sim-minutes of SUMO)")
    p.add_argument("--sim-minutes", type=float, default=3.0)
    p.add_argument("--texts", type=int, default=256, help="annotations to encode")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=str(Path(__file__).parent / "results/text_encoder.json"))
    p.add_argument("--torch-worker", nargs=2, type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.torch_worker:
        return torch_worker(*args.torch_worker)

    # why: the encoder loads JAX (the torch side's process never imports it)
    from cotdrive_jax.text.encoder import shipped_model_dir

    rows, notes = [], []
    texts, source = teacher_texts(args, rows, notes)
    flax = flax_section(texts, args)
    # The same batches for torch: our length order (stable), cut into chunks of --batch.
    order = np.argsort([-n for n in flax["tokens"]], kind="stable")
    sorted_texts = [texts[i] for i in order]
    folder = shipped_model_dir()
    work = Path(tempfile.mkdtemp(prefix="bench_text_"))
    torch_res = {n: run_torch(n, sorted_texts, folder, args, work) for n in TORCH_SETTINGS}

    enc32 = flax["float32"]["encoder"]
    b0 = torch_res[TORCH_SETTINGS[0]]["batch0"]
    valid = b0["attention_mask"].astype(bool)
    diff = float(np.abs(enc32.forward(b0["input_ids"], b0["attention_mask"])[valid]
                        - b0["hidden"][valid]).max())
    f32, b16 = flax["float32"]["features"], flax["bfloat16"]["features"]
    cos = (f32 * b16).sum(1) / np.linalg.norm(f32, axis=1) / np.linalg.norm(b16, axis=1)
    tokens = np.array(flax["tokens"])

    rows.append((f"texts: {len(texts)} annotations, MiniLM tokens (mean; max {tokens.max()})",
                 float(tokens.mean()), "tokens", None))
    for dtype in ("float32", "bfloat16"):
        ct = flax[dtype]["compile_s"]
        rows.append((f"Flax {dtype} compile per bucket, batch {args.batch} (mean of "
                     f"{len(ct)}: {min(ct)}-{max(ct)} tokens)", float(np.mean(list(ct.values()))),
                     "s", None))
    rows.append(("Flax tokenizer alone (tokenizers, tokenizer.json)", flax["tokenize_s"],
                 "sentences/s", None))
    for n in TORCH_SETTINGS:
        rows.append((f"torch tokenizer alone (AutoTokenizer), {n} thread(s)",
                     torch_res[n]["tokenize_s"], "sentences/s", None))
    fl32, fl16 = flax["float32"]["sent_s"], flax["bfloat16"]["sent_s"]
    rows.append((f"Flax fp32, batch {args.batch}, incl. tokenizer", fl32, "sentences/s", None))
    rows.append((f"Flax bf16 (f32 accumulate, norms f32), batch {args.batch}, incl. tokenizer",
                 fl16, "sentences/s", None))
    for n in TORCH_SETTINGS:
        t = torch_res[n]
        rows.append((f"torch fp32, {n} thread(s) OMP_WAIT_POLICY=PASSIVE, incl. tokenizer",
                     t["fp32_sent_s"], "sentences/s", None))
        rows.append((f"torch bf16 autocast, {n} thread(s) PASSIVE, incl. tokenizer",
                     t["bf16_sent_s"], "sentences/s", None))
    for n in TORCH_SETTINGS:
        t = torch_res[n]
        rows.append((f"ratio Flax fp32 / torch fp32 ({n} thread(s), PASSIVE)",
                     fl32 / t["fp32_sent_s"], "x", TARGET))
        rows.append((f"ratio Flax bf16 / torch fp32 ({n} thread(s), PASSIVE)",
                     fl16 / t["fp32_sent_s"], "x", TARGET))
        rows.append((f"ratio Flax bf16 / torch bf16 autocast ({n} thread(s), PASSIVE)",
                     fl16 / t["bf16_sent_s"], "x", None))
    rows.append(("max abs diff of last hidden states vs torch fp32 (valid tokens, batch 0)",
                 diff * 1e6, "x 1e-6", None))
    rows.append(("bf16 features: worst 1 - cosine similarity to fp32", float(1 - cos.min()) * 1e6,
                 "x 1e-6", None))

    # why: JAX loads only where it runs (the torch side's process never imports it)
    import jax

    result = {
        "benchmark": "text_encoder",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "python": platform.python_version()},
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
                 if k != "torch_worker"},
        "model": enc32.model_id,
        "texts_source": source,
        "jax": jax.__version__,
        "torch": torch_res[TORCH_SETTINGS[0]]["torch"],
        "compile_s": {d: {str(k): v for k, v in flax[d]["compile_s"].items()}
                      for d in ("float32", "bfloat16")},
        "traces": {d: flax[d]["traces"] for d in ("float32", "bfloat16")},
        "max_abs_diff_vs_torch": diff,
        "bf16_min_cosine": float(cos.min()),
        "notes": notes + [
            "sentences/s include tokenization on both sides; tokenizer-only rates are "
            "separate rows",
            "torch pads each length-sorted batch to its longest text; Flax pads to the next "
            "16-token bucket",
            "Flax runs each batch of 64 as micro-batches of <= 2048 tokens inside one jit "
            "(lax.map); torch runs the batch of 64 whole",
        ],
        "rows": [{"name": n, "value": v, "unit": u, "target": tg} for n, v, u, tg in rows],
    }
    write_json(args.out, result)
    print_rows(rows)
    print(f"\ntexts: {source}; wrote {args.out}")


if __name__ == "__main__":
    main()
