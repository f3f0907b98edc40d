"""The GPU bench's stages: forecaster, text encoder, student (see device_bench.py).

Each stage measures its models at the sizes of SIZES ("gpu", or "smoke" for --cpu-smoke)
and writes its section through `save()`. This module imports JAX and the package at its
top: device_bench.py imports it only in a stage process, after setting JAX_PLATFORMS
and the grain stand-in.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import jax
import ml_collections
import numpy as np
import text_encoder as tb
from device_models import minilm_folder, smollm2_folder
from device_results import log
from flax import nnx
from forecaster_jax import compile_forward, jax_train_setup, time_train_steps
from forecaster_job import INFER_BATCH, INFER_BATCHES, TRAIN_BATCH, read_job, timed, write_job

from cotdrive_jax.configs import common as config_common
from cotdrive_jax.data import forecast_inputs
from cotdrive_jax.data.tasks import get_task
from cotdrive_jax.lm.config import LMConfig
from cotdrive_jax.lm.generate import Generator
from cotdrive_jax.lm.model import build_model
from cotdrive_jax.lm.tokenizer import load_tokenizer, prompt_ids
from cotdrive_jax.text import encoder as enc_lib
from cotdrive_jax.text.dialogue import student_prompt
from cotdrive_jax.text.facts import facts_from_split
from cotdrive_jax.text.hf_weights import read_config
from cotdrive_jax.text.teachers import get_teacher
from tests.window_fixtures import make_windows, small_task

# The smoke run's forecaster: configs' `:tiny` less the parts whose CPU compile takes longest
# (the ensemble's members, the LSTM decoder, the interaction encoder); the model's own tests
# cover those, this run covers the bench's code.
SMOKE_FORECASTER = dict(ensemble="0", decoder="mlp", use_interaction=False, cross="mlp")
SMOKE_BUCKETS = (256,)  # one text-encoder compile instead of one per 16-token length
TINY_ENCODER = dict(num_layers=1, hidden_size=32, num_heads=2, intermediate_size=64)
TINY_LM = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2,
               num_attention_heads=4, num_key_value_heads=2, head_dim=8)


def windows(n: int, smoke: bool):
    """(arrays, task): `n` random-but-valid windows (the tests' fixture) with unit-norm
    384-d text features; paper shapes (highway task) or the tests' small task."""
    task = small_task() if smoke else get_task("highway")
    arrays = make_windows(task, n, seed=0, split="test")
    feat = np.random.default_rng(0).standard_normal((n, 384)).astype(np.float32)
    arrays["text_feat"] = feat / np.linalg.norm(feat, axis=1, keepdims=True)
    arrays["text_valid"] = np.ones(n, bool)
    return arrays, task


def scene_facts(arrays, task, n: int):
    idx = np.unique(np.linspace(0, len(arrays["lat"]) - 1, n).round().astype(np.int64))
    return facts_from_split(arrays, task, idx)


def stage_forecaster(args, size: dict, section: dict, save) -> None:
    arrays, task = windows(size["windows"], args.cpu_smoke)
    arrays = {k: arrays[k] for k in (*forecast_inputs.MODEL_FIELDS, "text_feat", "text_valid")}
    job_args = argparse.Namespace(steps=size["steps"], repeats=size["repeats"], ensemble="3x2",
                                  dtypes=",".join(size["dtypes"]), torch_modes="")
    with tempfile.TemporaryDirectory(prefix="device_forecaster_") as tmp:
        work = Path(tmp)
        write_job(arrays, task, job_args, work)  # the CPU bench's batches and settings
        if args.cpu_smoke:  # the configs' own tiny model (`:tiny`), same code
            tiny_model(work / "job.json")
        job, cfg, batches = read_job(work)
    section.update(model="tiny" if args.cpu_smoke else f"paper size, ensemble {cfg.ensemble}",
                   train_batch=TRAIN_BATCH, infer_batch=INFER_BATCH,
                   infer_batches=INFER_BATCHES, steps=job["steps"], repeats=job["repeats"],
                   config={k: cfg[k] for k in ("hidden", "heads", "interaction_layers",
                                               "dec_hidden", "ensemble", "hist_steps",
                                               "fut_steps", "num_agents", "text_dim")})
    save()
    for dtype in size["dtypes"]:
        cfg.dtype = dtype
        section[dtype] = forecaster_dtype(cfg, job, batches)
        log(f"forecaster {dtype}: {section[dtype]['train_samples_s']:.0f} samples/s, "
            f"10 x 128 in {section[dtype]['infer_s'] * 1e3:.2f} ms")
        save()


def tiny_model(job_file: Path) -> None:
    """Rewrite the job's model as config_common.tiny makes it (`configs/*.py:tiny`), with
    SMOKE_FORECASTER on top."""
    job = json.loads(job_file.read_text())
    c = ml_collections.ConfigDict({"model": job["model"], "train": {}, "eval": {}})
    config_common.tiny(c)
    c.model.update(SMOKE_FORECASTER)
    job["model"] = c.model.to_dict()
    job_file.write_text(json.dumps(job, default=list))


def forecaster_dtype(cfg, job: dict, batches: dict) -> dict:
    """bench/forecaster_jax.jax_dtype's training and inference timings, without its CPU
    profiles and RSS readings (the jax.profiler trace format differs on GPU)."""
    graphdef, _, state, step, tb, mesh = jax_train_setup(cfg, job, batches)
    rng = jax.random.key(0)
    c0 = time.perf_counter()
    compiled = step.lower(state, tb[0], rng).compile()
    compile_train = time.perf_counter() - c0
    state, first_loss, train_s, train_times = time_train_steps(compiled, state, tb, rng,
                                                                  job["repeats"])

    _, fcomp, p, r, ib, compile_infer = compile_forward(graphdef, state, batches["infer"],
                                                         mesh)
    jax.block_until_ready(fcomp(p, r, ib[0]))

    def run_infer():
        for b in ib:
            o = fcomp(p, r, b)
        jax.block_until_ready(o)

    run_infer()
    infer_s, infer_times = timed(run_infer, job["repeats"])
    return {"train_samples_s": len(tb) * TRAIN_BATCH / train_s, "train_times": train_times,
            "infer_s": infer_s, "infer_times": infer_times, "first_loss": first_loss,
            "compile_train_s": compile_train, "compile_infer_s": compile_infer}


def stage_text_encoder(args, size: dict, section: dict, save) -> None:
    arrays, task = windows(max(size["texts"], 64), args.cpu_smoke)
    facts = scene_facts(arrays, task, size["texts"])
    teacher = get_teacher("analytic")
    texts = [r.annotation for _, r in sorted(teacher.annotate_many(facts, cot=True),
                                              key=lambda x: x[0])]
    folder = minilm_folder()
    cfg = read_config(folder)
    if args.cpu_smoke:
        cfg = dataclasses.replace(cfg, **TINY_ENCODER)
    model = enc_lib.build_encoder(cfg)  # random weights of the real shapes
    section.update(model=("tiny, " if args.cpu_smoke else "") + "MiniLM-L6 config, random "
                   "weights", folder=str(folder), texts=len(texts), batch=size["text_batch"],
                   repeats=size["text_repeats"])
    save()
    for dtype in size["dtypes"]:
        buckets = SMOKE_BUCKETS if args.cpu_smoke else enc_lib.DEFAULT_BUCKETS
        enc = enc_lib.TextEncoder(model, enc_lib.load_tokenizer(folder),
                                  model_id=f"random:{folder.name}", dtype=dtype,
                                  max_length=enc_lib._tokenizer_max_length(folder),
                                  buckets=buckets)
        lengths = [len(s) for s in enc.tokenize(texts)]
        compiled = tb.compile_times(enc, lengths, size["text_batch"])
        rate = tb.rate(lambda e=enc: e.encode(texts, batch_size=size["text_batch"]),
                       len(texts), size["text_repeats"])
        section["mean_tokens"] = float(np.mean(lengths))
        section[dtype] = {"texts_s": rate, "compile_s": {str(k): v for k, v in compiled.items()}}
        log(f"text encoder {dtype}: {rate:.0f} texts/s")
        save()


def stage_student(args, size: dict, section: dict, save) -> None:
    folder = smollm2_folder(args.cpu_smoke)
    tok_folder = folder or minilm_folder()
    tok = load_tokenizer(tok_folder)
    if args.cpu_smoke:  # a tiny llama over whichever tokenizer is at hand
        cfg = LMConfig.from_hf({"model_type": "llama", "vocab_size": len(tok),
                                "max_position_embeddings": 4096, "rms_norm_eps": 1e-5,
                                "tie_word_embeddings": True, **TINY_LM})
        name = f"tiny llama, {tok_folder.parent.name}/{tok_folder.name} tokenizer"
    else:
        cfg = LMConfig.from_folder(folder)
        name = f"SmolLM2-135M config ({cfg.num_layers} layers x {cfg.hidden_size}), random weights"
    arrays, task = windows(64, args.cpu_smoke)
    n = size["annotations"]
    ids = [prompt_ids(tok, student_prompt(f)) for f in scene_facts(arrays, task, n)]
    lengths = [len(p) for p in ids]
    section.update(model=name, folder=str(tok_folder), annotations=len(ids),
                   new_tokens_per_annotation=size["ann_tokens"], eos="off (every row makes "
                   "new_tokens_per_annotation tokens)", prompt_tokens_mean=float(np.mean(lengths)),
                   prompt_tokens_max=int(max(lengths)), repeats=size["lm_repeats"])
    save()
    # bf16 first: the annotating dtype on a GPU ("auto"); fp32 after it if time is left
    for dtype in sorted(size["dtypes"], key=lambda d: d != "bfloat16"):
        model = build_model(cfg, rngs=nnx.Rngs(0), dtype=dtype)
        pad = tok.pad_token_id if tok.pad_token_id is not None else 0
        gen = Generator(model, pad_id=pad, eos_ids=(), dtype=dtype, batch_size=len(ids))
        t = time.perf_counter()
        gen.generate(ids, max_new_tokens=size["ann_tokens"])  # compiles prefill + decode
        cold = time.perf_counter() - t
        times, prefill = [], []
        for _ in range(size["lm_repeats"]):
            t = time.perf_counter()
            out = gen.generate(ids, max_new_tokens=size["ann_tokens"])
            times.append(time.perf_counter() - t)
            prefill.append(gen.stats["prefill_s"])
        warm = float(np.median(times))
        section[dtype] = {"annotations_s": warm, "times": times,
                          "prefill_s": float(np.median(prefill)), "compile_s": cold - warm,
                          "new_tokens": int(sum(map(len, out))),
                          "annotations_per_s": len(ids) / warm}
        log(f"student {dtype}: {len(ids)} annotations in {warm * 1e3:.1f} ms warm, "
            f"{cold:.1f} s cold")
        save()
