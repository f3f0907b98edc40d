"""The GPU-machine benchmark behind bench/device/run.sh: one stage per process, one JSON.

    python bench/device/device_bench.py init   --out F [--cpu-smoke] [--gpu NAME] [--budget S]
    python bench/device/device_bench.py forecaster|text_encoder|student --out F [--cpu-smoke]
    python bench/device/device_bench.py report --out F [--status STAGE=RC ...]
    python bench/device/device_bench.py prepare --models DIR

Stages (docs/device_bench.md has the why):
- forecaster: the paper-size model (model_config(), highway shapes, ensemble 3x2), fp32 and
  bf16: train samples/s at batch 64 (train.make_train_step: forward, stage-2 loss,
  backward, clip, Adam; every step waited for; median of repeats of 10 steps) and the
  paper's latency measure, 10 batches of 128 windows forward (median of repeats), with
  the compile times. Batches: bench/forecaster.write_job over random-but-valid windows
  (tests/window_fixtures.make_windows; no SUMO on the GPU machine).
- text_encoder: MiniLM-L6 (config + tokenizer of the shipped model) encoding analytic-
  teacher annotations of those windows at batch 64, tokenizer included, fp32 and bf16,
  with bench/text_encoder's own rate and compile_times.
- student: SmolLM2-135M (config + tokenizer of the shipped GGUF) producing 16 annotations
  of 16 student prompts at batch 16, greedy, 200 new tokens each, bf16 then fp32: the
  time of a warm call (lm.generate.Generator), its prefill part and the compile time.

Weights are a random initialisation of the real architectures: the 64 MiB a device call
may carry cannot hold MiniLM's 91 MB safetensors nor SmolLM2's 98 MB GGUF, and neither
forward pass depends on the values. The student runs with EOS off, so every row makes
exactly --ann-tokens tokens: the shipped weights made 16 x 200 = 3200 tokens at the same
cap on CPU (bench/results/lm_generate.json), so the work is the same.

Each stage writes its section into --out as it goes (atomically), so a stage killed by
run.sh's timeout leaves what it had measured; `report` marks the stages that did not end,
rebuilds the rows and prints them beside the GPU targets. Exit status 3: no GPU visible.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
import traceback
import types
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
for p in (ROOT / "bench", ROOT):  # bench/common.py, bench/forecaster.py, ...; the package
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from cotdrive_jax.io_utils import atomic_dir, write_json  # noqa: E402

STAGES = ("forecaster", "text_encoder", "student")
DTYPES = ("float32", "bfloat16")
TAG = {"float32": "fp32", "bfloat16": "bf16"}
NO_GPU = 3  # exit status: no GPU visible (run.sh stops there)
# GPU targets (issue 18) and the paper's numbers, in the units of the rows (ms).
INFER_TARGET_MS, INFER_PAPER = 20.0, "290 ms on an A40"
STUDENT_TARGET_MS, STUDENT_PAPER = 170.0, "170 ms for 16 scenes"
MODELS = Path(os.environ.get("COTDRIVE_DEVICE_MODELS") or HERE / "wheels" / "models")

# Sizes: the GPU run, and the CPU smoke run of the same code (tiny models, few steps).
SIZES = {
    "gpu": {"windows": 1280, "steps": 10, "repeats": 5, "dtypes": DTYPES, "texts": 512,
            "text_batch": 64, "text_repeats": 5, "annotations": 16, "ann_tokens": 200,
            "lm_repeats": 3},
    "smoke": {"windows": 64, "steps": 2, "repeats": 1, "dtypes": ("float32",), "texts": 16,
              "text_batch": 8, "text_repeats": 1, "annotations": 2, "ann_tokens": 4,
              "lm_repeats": 1},
}
# The smoke run's forecaster: configs' `:tiny` less the parts whose CPU compile takes longest
# (the ensemble's members, the LSTM decoder, the interaction encoder); the model's own tests
# cover those, this run covers the bench's code.
SMOKE_FORECASTER = dict(ensemble="0", decoder="mlp", use_interaction=False, cross="mlp")
SMOKE_BUCKETS = (256,)  # one text-encoder compile instead of one per 16-token length
TINY_ENCODER = dict(num_layers=1, hidden_size=32, num_heads=2, intermediate_size=64)
TINY_LM = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2,
               num_attention_heads=4, num_key_value_heads=2, head_dim=8)


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------ JSON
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


# ----------------------------------------------------------------------- environment
def stub_grain() -> None:
    """cotdrive_jax.train imports the input pipeline, which imports grain (a compiled
    wheel the GPU image lacks); the bench feeds batches itself, so where grain is
    missing a stand-in with the one base class the pipeline names at import is enough."""
    try:
        import grain  # noqa: F401
        return
    except Exception:  # missing (ImportError), or a carried wheel that does not load
        pass
    grain = types.ModuleType("grain")
    grain.__doc__ = "stand-in (bench/device): grain is not installed"
    grain.transforms = types.SimpleNamespace(Map=object)
    sys.modules["grain"] = grain


def versions() -> dict:
    from importlib import metadata

    out = {}
    for name in ("jax", "jaxlib", "flax", "optax", "numpy", "transformers", "tokenizers",
                 "ml_collections", "grain"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def device_info(smoke: bool) -> dict:
    """jax's first device; exits NO_GPU with one line when a GPU run sees none (smoke:
    True for --cpu-smoke and --allow-cpu)."""
    import jax

    try:
        dev = jax.devices()[0]
    except RuntimeError as e:  # a broken plugin: say so in one line
        print(f"device_bench: JAX found no device ({str(e).splitlines()[0]})", file=sys.stderr)
        raise SystemExit(NO_GPU) from None
    if not smoke and dev.platform != "gpu":
        print(f"device_bench: no GPU visible to JAX {jax.__version__} (its first device is "
              f"{dev.platform}: {dev.device_kind}); use --cpu-smoke for the CPU check",
              file=sys.stderr)
        raise SystemExit(NO_GPU)
    return {"platform": dev.platform, "kind": dev.device_kind, "count": jax.device_count(),
            "versions": {**versions(), **({"grain": "stand-in (not installed)"} if (getattr(
                sys.modules.get("grain"), "__doc__", None) or "").startswith("stand-in")
                else {})}}


# ------------------------------------------------------------------------- the data
def windows(n: int, smoke: bool):
    """(arrays, task): `n` random-but-valid windows (the tests' fixture) with unit-norm
    384-d text features; paper shapes (highway task) or the tests' small task."""
    import numpy as np

    from cotdrive_jax.data.tasks import get_task
    from tests.window_fixtures import make_windows, small_task

    task = small_task() if smoke else get_task("highway")
    arrays = make_windows(task, n, seed=0, split="test")
    feat = np.random.default_rng(0).standard_normal((n, 384)).astype(np.float32)
    arrays["text_feat"] = feat / np.linalg.norm(feat, axis=1, keepdims=True)
    arrays["text_valid"] = np.ones(n, bool)
    return arrays, task


def scene_facts(arrays, task, n: int):
    import numpy as np

    from cotdrive_jax.text.facts import facts_from_split

    idx = np.unique(np.linspace(0, len(arrays["lat"]) - 1, n).round().astype(np.int64))
    return facts_from_split(arrays, task, idx)


# ------------------------------------------------------------------------ forecaster
def stage_forecaster(args, size: dict, section: dict, save) -> None:
    import tempfile

    import forecaster as fb

    from cotdrive_jax.data import forecast_inputs

    arrays, task = windows(size["windows"], args.cpu_smoke)
    arrays = {k: arrays[k] for k in (*forecast_inputs.MODEL_FIELDS, "text_feat", "text_valid")}
    job_args = argparse.Namespace(steps=size["steps"], repeats=size["repeats"], ensemble="3x2",
                                  dtypes=",".join(size["dtypes"]), torch_modes="")
    with tempfile.TemporaryDirectory(prefix="device_forecaster_") as tmp:
        work = Path(tmp)
        fb.write_job(arrays, task, job_args, work)  # the CPU bench's batches and settings
        if args.cpu_smoke:  # the configs' own tiny model (`:tiny`), same code
            tiny_model(work / "job.json")
        job, cfg, batches = fb.read_job(work)
    section.update(model="tiny" if args.cpu_smoke else f"paper size, ensemble {cfg.ensemble}",
                   train_batch=fb.TRAIN_BATCH, infer_batch=fb.INFER_BATCH,
                   infer_batches=fb.INFER_BATCHES, steps=job["steps"], repeats=job["repeats"],
                   config={k: cfg[k] for k in ("hidden", "heads", "interaction_layers",
                                               "dec_hidden", "ensemble", "hist_steps",
                                               "fut_steps", "num_agents", "text_dim")})
    save()
    for dtype in size["dtypes"]:
        cfg.dtype = dtype
        section[dtype] = forecaster_dtype(fb, cfg, job, batches)
        log(f"forecaster {dtype}: {section[dtype]['train_samples_s']:.0f} samples/s, "
            f"10 x 128 in {section[dtype]['infer_s'] * 1e3:.2f} ms")
        save()


def tiny_model(job_file: Path) -> None:
    """Rewrite the job's model as config_common.tiny makes it (`configs/*.py:tiny`), with
    SMOKE_FORECASTER on top."""
    import ml_collections

    from cotdrive_jax.configs import common as config_common

    job = json.loads(job_file.read_text())
    c = ml_collections.ConfigDict({"model": job["model"], "train": {}, "eval": {}})
    config_common.tiny(c)
    c.model.update(SMOKE_FORECASTER)
    job["model"] = c.model.to_dict()
    job_file.write_text(json.dumps(job, default=list))


def forecaster_dtype(fb, cfg, job: dict, batches: dict) -> dict:
    """bench/forecaster.jax_dtype's training and inference timings, without its CPU
    profiles and RSS readings (the jax.profiler trace format differs on GPU)."""
    import jax
    from flax import nnx

    from cotdrive_jax import sharding

    graphdef, _, state, step, tb, mesh = fb.jax_train_setup(cfg, job, batches)
    rng = jax.random.key(0)
    c0 = time.perf_counter()
    compiled = step.lower(state, tb[0], rng).compile()
    compile_train = time.perf_counter() - c0
    state, first_loss, train_s, train_times = fb.time_train_steps(compiled, state, tb, rng,
                                                                  job["repeats"])

    @jax.jit
    def forward(p, r, batch):
        return nnx.merge(graphdef, p, r)(batch)

    ib = [sharding.shard_batch(b, mesh) for b in batches["infer"]]
    p, r = state["params"], state["rest"]
    c0 = time.perf_counter()
    fcomp = forward.lower(p, r, ib[0]).compile()
    compile_infer = time.perf_counter() - c0
    jax.block_until_ready(fcomp(p, r, ib[0]))

    def run_infer():
        for b in ib:
            o = fcomp(p, r, b)
        jax.block_until_ready(o)

    run_infer()
    infer_s, infer_times = fb.timed(run_infer, job["repeats"])
    return {"train_samples_s": len(tb) * fb.TRAIN_BATCH / train_s, "train_times": train_times,
            "infer_s": infer_s, "infer_times": infer_times, "first_loss": first_loss,
            "compile_train_s": compile_train, "compile_infer_s": compile_infer}


# ---------------------------------------------------------------------- text encoder
def minilm_folder() -> Path:
    """Config + tokenizer of MiniLM-L6: the carried copy, else the shipped package's."""
    from cotdrive_jax.text.encoder import shipped_model_dir

    carried = MODELS / "minilm"
    if (carried / "config.json").is_file():
        return carried
    try:
        return shipped_model_dir()
    except FileNotFoundError as e:
        raise SystemExit(f"device_bench: no MiniLM config/tokenizer ({carried} is missing and "
                         f"{e}); run bench/device/run.sh --prepare where it is installed") from e


def stage_text_encoder(args, size: dict, section: dict, save) -> None:
    import dataclasses

    import numpy as np
    import text_encoder as tb

    from cotdrive_jax.text import encoder as enc_lib
    from cotdrive_jax.text.hf_weights import read_config
    from cotdrive_jax.text.teachers import get_teacher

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


# --------------------------------------------------------------------------- student
def smollm2_folder(smoke: bool) -> Path | None:
    """Config + tokenizer of the shipped SmolLM2: the carried skeleton, else one built
    from the installed GGUF (the smoke run falls back to None: MiniLM's tokenizer)."""
    carried = MODELS / "smollm2"
    if (carried / "config.json").is_file():
        return carried
    if smoke:
        return None
    from cotdrive_jax.lm.gguf import cache_root

    try:
        return smollm2_skeleton(cache_root() / "device-bench-smollm2")
    except FileNotFoundError as e:
        raise SystemExit(f"device_bench: no SmolLM2 config/tokenizer ({carried} is missing and "
                         f"{e}); run bench/device/run.sh --prepare where it is installed") from e


def smollm2_skeleton(dest: Path) -> Path:
    """`dest`: config.json, generation_config.json and the tokenizer of the shipped GGUF
    (read from its metadata; no weights). Kept when it is already there."""
    from cotdrive_jax.lm import gguf as lmgguf

    path = lmgguf.shipped_smollm2_gguf()
    stamp = {"source": path.name, "bytes": path.stat().st_size}
    if (dest / "skeleton.json").is_file() and json.loads(
            (dest / "skeleton.json").read_text()).get("bytes") == stamp["bytes"]:
        return dest
    _, config = lmgguf.read_metadata(lmgguf._open(path), path)
    with atomic_dir(dest) as tmp:
        write_json(tmp / "config.json", config)
        write_json(tmp / "generation_config.json", {
            k: config[k] for k in ("bos_token_id", "eos_token_id", "pad_token_id")})
        lmgguf._save_tokenizer(path, tmp)
        write_json(tmp / "skeleton.json", {**stamp, "note": "config and tokenizer only; "
                                           "bench/device builds random weights of this shape"})
    return dest


def stage_student(args, size: dict, section: dict, save) -> None:
    import numpy as np
    from flax import nnx

    from cotdrive_jax.lm.config import LMConfig
    from cotdrive_jax.lm.generate import Generator
    from cotdrive_jax.lm.model import build_model
    from cotdrive_jax.lm.tokenizer import load_tokenizer, prompt_ids
    from cotdrive_jax.text.dialogue import student_prompt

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


# ------------------------------------------------------------------- init / report
def cmd_init(args) -> None:
    import common

    write_json(args.out, {
        "benchmark": "device", "mode": "cpu-smoke" if args.cpu_smoke else "gpu",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": common.machine(),
        "gpu": args.gpu, "budget_s": args.budget,
        "stages": {s: {"status": "pending"} for s in STAGES},
        "targets": {"forecaster_infer_10x128_s": INFER_TARGET_MS / 1e3,
                    "student_16_annotations_s": STUDENT_TARGET_MS / 1e3},
        "paper": {"forecaster_infer_10x128": INFER_PAPER, "student_16_annotations":
                  STUDENT_PAPER},
        "notes": ["weights: random initialisations of the real architectures (the 64 MiB a "
                  "device call carries holds neither MiniLM's nor SmolLM2's weights; timing "
                  "does not depend on the values)",
                  "student: EOS off, every row makes new_tokens_per_annotation tokens (the "
                  "shipped weights made 16 x 200 at that cap on CPU)"],
        "rows": []})


def cmd_report(args) -> int:
    d = load(args.out)
    if not d:
        print(f"device_bench: {args.out} was not written", file=sys.stderr)
        return 1
    stages = d.setdefault("stages", {})
    for item in args.status:
        name, _, rc = item.partition("=")
        st = stages.setdefault(name, {})
        if rc == "skipped":
            st["status"] = "skipped (time budget spent)"
        elif rc in ("124", "137"):
            st["status"] = "timeout"
        elif rc != "0" and st.get("status") in (None, "pending", "running", "ok"):
            st["status"] = f"failed (exit {rc})"
    d = update(args.out, stages=stages)
    smoke = d.get("mode") == "cpu-smoke"
    dev = d.get("device", {})
    print(f"\n{d.get('mode')} on {dev.get('kind') or d.get('gpu') or '?'} "
          f"(jax {dev.get('versions', {}).get('jax', '?')}), {d.get('date')}")
    width = max([len(r["name"]) for r in d["rows"]] + [40])
    print(f"{'measure':{width}s} {'value':>12s}  {'unit':10s} {'GPU target':24s} paper")
    for r in d["rows"]:
        tg = ""
        if r["target_max"] is not None:
            met = "n/a on CPU" if smoke else ("met" if r["value"] <= r["target_max"] else
                                              "MISSED")
            tg = f"<= {r['target_max']:g} ({met})"
        print(f"{r['name']:{width}s} {r['value']:12,.3f}  {r['unit']:10s} {tg:24s} "
              f"{r['paper'] or ''}")
    bad = {s: v.get("status") for s, v in stages.items() if v.get("status") != "ok"}
    for s, v in bad.items():
        print(f"stage {s}: {v}" + (f": {stages[s]['error']}" if stages[s].get("error") else ""))
    print(f"wrote {args.out}")
    return 1 if bad else 0


def cmd_prepare(args) -> None:
    """Config + tokenizer folders of the two models for the carried folder (no weights)."""
    from cotdrive_jax.text.encoder import shipped_model_dir

    src = shipped_model_dir()
    with atomic_dir(args.models / "minilm") as tmp:
        for f in src.iterdir():
            if f.is_file() and f.suffix in (".json", ".txt") and f.name != "data_config.json":
                shutil.copy2(f, tmp / f.name)
    smollm2_skeleton(args.models / "smollm2")
    for sub in ("minilm", "smollm2"):
        files = sorted(p.name for p in (args.models / sub).iterdir())
        print(f"{args.models / sub}: {', '.join(files)}")


# ---------------------------------------------------------------------------- main
def run_stage(args) -> None:
    smoke = args.cpu_smoke
    size = dict(SIZES["smoke" if smoke else "gpu"])
    for item in args.set:  # trials: --set annotations=2 --set 'dtypes=["float32"]'
        key, _, value = item.partition("=")
        if key not in size:
            raise SystemExit(f"device_bench: --set {key}: not one of {sorted(size)}")
        size[key] = json.loads(value)
    if smoke:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    stub_grain()
    dev = device_info(smoke or args.allow_cpu)
    name = args.command
    t0 = time.perf_counter()
    update(args.out, device=dev, stage=(name, {"status": "running", "started":
                                                time.strftime("%H:%M:%S")}))
    section: dict = {}

    def save():
        update(args.out, **{name: section},
               stage=(name, {"seconds": round(time.perf_counter() - t0, 2)}))

    fn = {"forecaster": stage_forecaster, "text_encoder": stage_text_encoder,
          "student": stage_student}[name]
    try:
        fn(args, size, section, save)
    except BaseException as e:
        if isinstance(e, SystemExit) and e.code in (0, None):
            raise
        last = traceback.format_exception_only(type(e), e)[-1].strip()
        update(args.out, **{name: section}, stage=(name, {
            "status": "failed", "error": last[:500],
            "seconds": round(time.perf_counter() - t0, 2)}))
        raise
    update(args.out, **{name: section}, stage=(name, {
        "status": "ok", "seconds": round(time.perf_counter() - t0, 2)}))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("command", choices=("init", *STAGES, "report", "prepare"))
    p.add_argument("--out", type=Path, help="the result JSON")
    p.add_argument("--cpu-smoke", action="store_true", help="tiny sizes, CPU")
    p.add_argument("--allow-cpu", action="store_true",
                   help="a stage at GPU sizes on whatever JAX has (a dry run of the GPU path)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                   help="a stage: override one of SIZES' entries (trials)")
    p.add_argument("--gpu", default=None, help="init: the GPU's name (nvidia-smi)")
    p.add_argument("--budget", type=float, default=None, help="init: run.sh's budget (s)")
    p.add_argument("--status", nargs="*", default=[], help="report: STAGE=EXIT_STATUS ...")
    p.add_argument("--models", type=Path, default=MODELS, help="prepare: where to write")
    args = p.parse_args(argv)
    if args.command == "prepare":
        cmd_prepare(args)
        return 0
    if args.out is None:
        p.error("--out is required")
    if args.command == "init":
        cmd_init(args)
        return 0
    if args.command == "report":
        return cmd_report(args)
    run_stage(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
