"""Student-LM generation: our Flax SmolLM2-135M vs transformers' PyTorch generate, same weights.

    python bench/lm_generate.py [--model HF_FOLDER] [--windows DIR] [--new-tokens 32]
        [--ann-tokens 200] [--repeats 2] [--out bench/results/lm_generate.json]

Measures, in one run:
- the weights: the shipped SmolLM2-135M-Instruct GGUF (Q4_1, dequantised) converted once to
  an HF folder (cotdrive_jax.lm.gguf.convert_gguf, cached), or `--model`; both sides load
  that folder;
- the prompts: the student prompts (dialogue.student_prompt, chat template) of 16 real
  windows, spread over a test split (`--windows`, or windows cut from a fresh 3-minute
  SUMO highway run); batch 1 uses the first, batch 16 all of them;
- prefill latency (a generate call with 1 new token, prompts cut to their first
  `--prompt-tokens` tokens) and decode tokens/s (batch x
  (new_tokens - 1) / (time of a new_tokens call - time of the 1-token call)), greedy, EOS
  off so every row makes exactly new_tokens tokens, at batch 1 and 16, fp32 and bf16.
  Ours: Generator (jitted prefill + on-device decode loop), warm (compile times reported
  separately). transformers: `generate` in subprocesses with OMP_WAIT_POLICY=PASSIVE at 2
  threads and at 1 thread (docs/design.md 9.2: never only torch's spin-waiting default);
  bf16 there is the model cast to bfloat16. torch pads each batch to its longest prompt,
  ours to the next length bucket. Medians of `--repeats` calls after a warm-up call;
- annotations/s for the paper's 16-scene measure: the 16 full prompts (~800-1400 tokens)
  at batch 16 (prefill included; ours warm, after a first compiling call), greedy, up
  to `--ann-tokens` new tokens with EOS on (both sides stop rows at EOS);
- parity: greedy tokens of the fp32 batch-16 run equal between the two, and the max abs
  difference of the last-position logits of each prompt.
Prints a table and writes JSON (atomically). Target: >= 2x transformers' decode tokens/s
at batch 16.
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

from common import median_time, print_rows  # noqa: E402

from cotdrive_jax.data import simulate, store  # noqa: E402
from cotdrive_jax.data.tasks import get_task  # noqa: E402
from cotdrive_jax.data.windows import make_windows, split_windows  # noqa: E402
from cotdrive_jax.io_utils import write_json  # noqa: E402
from cotdrive_jax.text.dialogue import student_prompt  # noqa: E402
from cotdrive_jax.text.facts import facts_from_split  # noqa: E402

TORCH_SETTINGS = (2, 1)  # threads, each with OMP_WAIT_POLICY=PASSIVE
BATCHES = (1, 16)
DTYPES = ("float32", "bfloat16")
TARGET = 2.0


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------- prompts
def student_prompts(args) -> tuple[list[str], str]:
    if args.windows:
        arrays = store.load_split(args.windows, "test")
        task = store.task_from_meta(store.load_meta(args.windows))
        source = str(args.windows)
    else:
        task = get_task("highway")
        table = simulate.simulate_highway(args.sim_minutes, seed=0, progress=False)
        arrays = split_windows(make_windows(table, task, seed=0))["test"]
        source = f"SUMO highway {args.sim_minutes:g} min, seed 0 (test split)"
    n = len(arrays["lat"])
    idx = np.unique(np.linspace(0, n - 1, min(max(BATCHES), n)).round().astype(np.int64))
    return [student_prompt(f) for f in facts_from_split(arrays, task, idx)], source


def measure(gen_fn, prompts, new_tokens: int, repeats: int) -> dict:
    """prefill_s / decode tok/s of `gen_fn(prompts, max_new_tokens)` (already warm)."""
    first = median_time(lambda: gen_fn(prompts, 1), repeats)
    full = median_time(lambda: gen_fn(prompts, new_tokens), repeats)
    return {"prefill_s": first, "full_s": full,
            "decode_tok_s": len(prompts) * (new_tokens - 1) / max(full - first, 1e-9)}


# ------------------------------------------------------------------------------- Flax
def flax_section(folder: Path, ids: list[list[int]], eos: tuple[int, ...], args) -> dict:
    # why: the package's LM loads JAX (the torch side's process never imports it)
    from cotdrive_jax.lm.generate import Generator
    from cotdrive_jax.lm.load import load_hf

    t = time.perf_counter()
    model, cfg = load_hf(folder)
    res: dict = {"load_s": time.perf_counter() - t}
    for dtype in DTYPES:
        gen = Generator(model, pad_id=cfg.pad_token_id, eos_ids=(), dtype=dtype)

        def run(prompts, n, gen=gen):
            return gen.generate(prompts, max_new_tokens=n)

        out: dict = {}
        for b in BATCHES:
            prompts = [p[: args.prompt_tokens] for p in ids[:b]]
            t = time.perf_counter()
            tokens = run(prompts, args.new_tokens)  # compiles prefill + decode
            cold = time.perf_counter() - t
            run(prompts, 1)
            m = measure(run, prompts, args.new_tokens, args.repeats)
            out[b] = {**m, "compile_s": cold - m["full_s"], "tokens": tokens}
            log(f"Flax {dtype} batch {b}: {out[b]['decode_tok_s']:.1f} tok/s, prefill "
                f"{out[b]['prefill_s']:.2f} s, compile {out[b]['compile_s']:.1f} s")
        if dtype in args.flax_ann_dtypes.split(","):
            gen.eos_ids = eos
            t = time.perf_counter()
            gen.generate(ids, max_new_tokens=args.ann_tokens)  # compiles the long bucket
            cold = time.perf_counter() - t
            t = time.perf_counter()
            ann = gen.generate(ids, max_new_tokens=args.ann_tokens)
            ann_s = time.perf_counter() - t
            out["annotate"] = {"s": ann_s, "annotations_s": len(ids) / ann_s,
                               "compile_s": cold - ann_s, "new_tokens": sum(map(len, ann)),
                               "prefill_s": gen.stats["prefill_s"], "tokens": ann}
            log(f"Flax {dtype} annotations: {ann_s:.1f} s warm, {cold:.1f} s cold")
        out["traces"] = {"x".join(map(str, k[1:])) + f" {k[0]}": v
                         for k, v in gen.traces.items()}
        res[dtype] = out
    # last-position logits of each (cut) prompt, fp32, for the parity row (one left-padded
    # batch)
    from flax import nnx

    cut = [p[: args.prompt_tokens] for p in ids]
    length = max(map(len, cut))
    batch = np.full((len(cut), length), cfg.pad_token_id or 0, np.int32)
    mask = np.zeros(batch.shape, bool)
    for r, p in enumerate(cut):
        batch[r, length - len(p):], mask[r, length - len(p):] = p, True

    def last_logits(m, x, k):
        return m.logits(m.hidden_states(x, attention_mask=k)[0][:, -1])

    last = nnx.jit(last_logits)(model, batch, mask)
    res["last_logits"] = np.asarray(last)
    return res


# ------------------------------------------------------------------------------ torch
def torch_worker(payload: Path, out: Path) -> None:
    """Runs in a subprocess whose OMP_* environment was set before torch was imported."""
    # why: torch loads only in the torch side's process (never beside JAX)
    import torch
    from transformers import AutoModelForCausalLM

    job = json.loads(payload.read_text())
    threads, ids, repeats = job["threads"], job["ids"], job["repeats"]
    torch.set_num_threads(threads)
    pad = job["pad_id"]

    def batch(prompts):
        length = max(map(len, prompts))
        x = torch.full((len(prompts), length), pad, dtype=torch.long)
        m = torch.zeros_like(x)
        for r, p in enumerate(prompts):
            x[r, length - len(p):] = torch.tensor(p)
            m[r, length - len(p):] = 1
        return x, m, length

    result = {"threads": torch.get_num_threads(), "omp_wait_policy":
              os.environ.get("OMP_WAIT_POLICY"), "torch": torch.__version__}
    for dtype in job["dtypes"]:
        model = AutoModelForCausalLM.from_pretrained(
            job["folder"], dtype=getattr(torch, dtype)).eval()

        def run(prompts, n, eos=None, model=model):
            x, m, length = batch(prompts)
            with torch.inference_mode():
                y = model.generate(input_ids=x, attention_mask=m, do_sample=False,
                                   max_new_tokens=n, min_new_tokens=1 if eos else n,
                                   pad_token_id=pad, eos_token_id=eos)
            return y[:, length:].tolist()

        res: dict = {}
        for b in BATCHES:
            prompts = [p[: job["prompt_tokens"]] for p in ids[:b]]
            tokens = run(prompts, job["new_tokens"])  # warm-up
            res[b] = {**measure(run, prompts, job["new_tokens"], repeats), "tokens": tokens}
            log(f"torch {dtype} {threads} thread(s) batch {b}: {res[b]['decode_tok_s']:.1f} tok/s")
        if dtype in job["ann_dtypes"] and threads in job["ann_threads"]:
            t = time.perf_counter()
            ann = run(ids, job["ann_tokens"], eos=job["eos"])
            ann_s = time.perf_counter() - t
            eos = set(job["eos"])
            ann = [r[: next((j + 1 for j, t in enumerate(r) if t in eos), len(r))] for r in ann]
            res["annotate"] = {"s": ann_s, "annotations_s": len(ids) / ann_s,
                               "new_tokens": sum(map(len, ann)), "tokens": ann}
            log(f"torch {dtype} {threads} thread(s) annotations: {ann_s:.1f} s")
        if dtype == "float32":
            with torch.inference_mode():
                result["last_logits"] = [
                    model(torch.tensor([p[: job["prompt_tokens"]]])).logits[0, -1].tolist()
                    for p in ids]
        result[dtype] = res
    Path(out).write_text(json.dumps(result))


def run_torch(threads: int, job: dict, work: Path) -> dict:
    payload = work / f"torch{threads}.in.json"
    out = work / f"torch{threads}.out.json"
    payload.write_text(json.dumps({**job, "threads": threads}))
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": str(threads),
           "MKL_NUM_THREADS": str(threads), "HF_HUB_OFFLINE": "1",
           "TOKENIZERS_PARALLELISM": "false"}
    subprocess.run([sys.executable, __file__, "--torch-worker", str(payload), str(out)],
                   check=True, env=env)
    res = json.loads(out.read_text())
    for dtype in DTYPES:  # JSON keys are strings
        res[dtype] = {(int(k) if k.isdigit() else k): v for k, v in res[dtype].items()}
    return res


# ------------------------------------------------------------------------------- main
def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, default=None,
                   help="HF folder (default: the shipped SmolLM2 GGUF, converted and cached)")
    p.add_argument("--windows", type=Path, default=None,
                   help="prepared windows folder (default: simulate --sim-minutes of SUMO)")
    p.add_argument("--sim-minutes", type=float, default=3.0)
    p.add_argument("--new-tokens", type=int, default=32)
    p.add_argument("--prompt-tokens", type=int, default=128,
                   help="the prefill/decode measures use each prompt's first N tokens")
    p.add_argument("--ann-tokens", type=int, default=200)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--flax-ann-dtypes", default="bfloat16",
                   help="comma list of Flax dtypes that run the annotation measure")
    p.add_argument("--torch-ann-dtypes", default="float32",
                   help="comma list of torch dtypes that run the annotation measure")
    p.add_argument("--torch-ann-threads", default="2",
                   help="comma list of torch thread settings that run the annotation measure")
    p.add_argument("--ann-prompt-tokens", type=int, default=0,
                   help="cut the annotation prompts to N tokens (0: full; for smoke tests)")
    p.add_argument("--out", default=str(Path(__file__).parent / "results/lm_generate.json"))
    p.add_argument("--torch-worker", nargs=2, type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.torch_worker:
        return torch_worker(*args.torch_worker)

    # why: the package's LM loads JAX (the torch side's process never imports it)
    from cotdrive_jax.lm.tokenizer import eos_ids, load_tokenizer, prompt_ids

    notes = []
    t = time.perf_counter()
    if args.model is None:
        # why: the package's LM loads JAX (the torch side's process never imports it)
        from cotdrive_jax.lm.gguf import convert_gguf, shipped_smollm2_gguf

        gguf = shipped_smollm2_gguf()
        folder = convert_gguf(gguf)
        model_name = f"{gguf.name} (converted: {folder})"
    else:
        folder, model_name = args.model, str(args.model)
    convert_s = time.perf_counter() - t
    tok = load_tokenizer(folder)
    texts, source = student_prompts(args)
    ids = [prompt_ids(tok, s) for s in texts]
    if args.ann_prompt_tokens:
        ids = [p[: args.ann_prompt_tokens] for p in ids]
    eos = eos_ids(tok)
    # why: the package's LM loads JAX (the torch side's process never imports it)
    from cotdrive_jax.lm.config import LMConfig

    cfg = LMConfig.from_folder(folder)
    pad = cfg.pad_token_id if cfg.pad_token_id is not None else tok.pad_token_id

    work = Path(tempfile.mkdtemp(prefix="bench_lm_"))
    log(f"prompts ready ({len(ids)}); Flax section (work dir {work})")
    flax = flax_section(folder, ids, eos, args)
    np.savez(work / "flax_last_logits.npz", flax["last_logits"])
    (work / "flax.json").write_text(json.dumps(
        {d: {str(k): v for k, v in flax[d].items()} for d in DTYPES}))
    job = {"ids": ids, "repeats": args.repeats, "folder": str(folder), "pad_id": pad,
           "new_tokens": args.new_tokens, "ann_tokens": args.ann_tokens,
           "prompt_tokens": args.prompt_tokens, "eos": list(eos),
           "dtypes": list(DTYPES), "ann_dtypes": args.torch_ann_dtypes.split(","),
           "ann_threads": [int(n) for n in args.torch_ann_threads.split(",")]}
    torch_res = {n: run_torch(n, job, work) for n in TORCH_SETTINGS}

    lengths = np.array([len(s) for s in ids])
    rows = [(f"prompts: {len(ids)} student prompts, SmolLM2 tokens (mean; {lengths.min()}-"
             f"{lengths.max()})", float(lengths.mean()), "tokens", None),
            ("Flax load of the converted folder (load_hf)", flax["load_s"], "s", None)]
    for dtype in DTYPES:
        for b in BATCHES:
            rows.append((f"Flax {dtype} compile, batch {b} (prefill + decode)",
                         flax[dtype][b]["compile_s"], "s", None))
    for b in BATCHES:
        for dtype in DTYPES:
            rows.append((f"Flax {dtype} prefill, batch {b}", flax[dtype][b]["prefill_s"] * 1e3,
                         "ms", None))
            for n in TORCH_SETTINGS:
                rows.append((f"torch {dtype} prefill, batch {b}, {n} thread(s) PASSIVE",
                             torch_res[n][dtype][b]["prefill_s"] * 1e3, "ms", None))
    for b in BATCHES:
        for dtype in DTYPES:
            rows.append((f"Flax {dtype} decode, batch {b}", flax[dtype][b]["decode_tok_s"],
                         "tokens/s", None))
            for n in TORCH_SETTINGS:
                rows.append((f"torch {dtype} decode, batch {b}, {n} thread(s) PASSIVE",
                             torch_res[n][dtype][b]["decode_tok_s"], "tokens/s", None))
    for b in BATCHES:
        best_torch = max(torch_res[n][d][b]["decode_tok_s"] for n in TORCH_SETTINGS
                         for d in DTYPES)
        for dtype in DTYPES:
            for n in TORCH_SETTINGS:
                rows.append((f"ratio decode Flax {dtype} / torch {dtype}, batch {b} ({n} "
                             f"thread(s), PASSIVE)", flax[dtype][b]["decode_tok_s"]
                             / torch_res[n][dtype][b]["decode_tok_s"], "x",
                             TARGET if b == 16 else None))
        best = max(flax[d][b]["decode_tok_s"] for d in DTYPES)
        rows.append((f"ratio decode best Flax / best torch setting, batch {b}",
                     best / best_torch, "x", TARGET if b == 16 else None))
    for dtype in DTYPES:
        a = flax[dtype].get("annotate")
        if a:
            rows.append((f"Flax {dtype} annotations, 16 scenes at batch 16, <= "
                         f"{args.ann_tokens} new tokens ({a['new_tokens']} made), warm",
                         a["annotations_s"], "annotations/s", None))
            rows.append(("  of which prefill (16 x ~1000-token prompts)", a["prefill_s"],
                         "s", None))
            rows.append(("  compile of that bucket (first call minus warm call)",
                         a["compile_s"], "s", None))
        for n in TORCH_SETTINGS:
            t = torch_res[n][dtype].get("annotate")
            if t:
                rows.append((f"torch {dtype} annotations, same, {n} thread(s) PASSIVE "
                             f"({t['new_tokens']} made)", t["annotations_s"], "annotations/s",
                             None))
    ref = torch_res[TORCH_SETTINGS[0]]
    same = np.mean([a == b for a, b in zip(flax["float32"][16]["tokens"],
                                          ref["float32"][16]["tokens"], strict=True)])
    diff = float(np.abs(flax["last_logits"] - np.asarray(ref["last_logits"])).max())
    rows.append((f"parity: rows with identical greedy tokens, fp32 batch 16 x "
                 f"{args.new_tokens}", float(same) * 100, "%", None))
    if "annotate" in flax["float32"] and "annotate" in ref["float32"]:
        ann_same = np.mean([a == b for a, b in zip(flax["float32"]["annotate"]["tokens"],
                                                  ref["float32"]["annotate"]["tokens"],
                                                  strict=True)])
        rows.append((f"parity: identical fp32 annotations (<= {args.ann_tokens} tokens)",
                     float(ann_same) * 100, "%", None))
    rows.append((f"parity: max abs last-position logit diff vs torch fp32 (16 prompts, "
                 f"{args.prompt_tokens} tokens)", diff,
                 "logit", None))

    # why: JAX loads only where it runs (the torch side's process never imports it)
    import jax

    def strip(d):
        return {str(k): ({kk: vv for kk, vv in v.items() if kk != "tokens"}
                         if isinstance(v, dict) else v) for k, v in d.items()}

    result = {
        "benchmark": "lm_generate",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "python": platform.python_version(),
                    "load_average": os.getloadavg()},
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
                 if k != "torch_worker"},
        "model": model_name,
        "convert_or_cache_s": convert_s,
        "prompts_source": source,
        "jax": jax.__version__,
        "torch": ref["torch"],
        "flax": {d: strip(flax[d]) for d in DTYPES},
        "torch_runs": {str(n): {d: strip(torch_res[n][d]) for d in DTYPES}
                       for n in TORCH_SETTINGS},
        "max_abs_logit_diff_vs_torch": diff,
        "notes": notes + [
            "decode tokens/s = batch x (new_tokens - 1) / (t(new_tokens) - t(1)) on both sides",
            "EOS off in the prefill/decode measures; on in the annotation measure",
            "torch bf16 = model cast to bfloat16; Flax bf16 = bf16 matrices and KV cache, f32 "
            "accumulation, norms/softmax/logits f32",
        ],
        "rows": [{"name": n, "value": v, "unit": u, "target": tg} for n, v, u, tg in rows],
    }
    write_json(args.out, result)
    print_rows(rows, width=84)
    print(f"\nprompts: {source}; weights: {model_name}; wrote {args.out}")


if __name__ == "__main__":
    main()
