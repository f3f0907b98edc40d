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
from importlib import metadata
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
for p in (ROOT / "bench", ROOT):  # bench/common.py, bench/forecaster_job.py, ...; the package
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

import common  # noqa: E402
from device_models import MODELS, minilm_folder, smollm2_skeleton  # noqa: E402
from device_results import (  # noqa: E402
    DTYPES,
    INFER_PAPER,
    INFER_TARGET_MS,
    NO_GPU,
    STAGES,
    STUDENT_PAPER,
    STUDENT_TARGET_MS,
    load,
    update,
)

from cotdrive_jax.io_utils import atomic_dir, write_json  # noqa: E402

# The bench's pieces: device_results.py (the JSON and its rows), device_models.py (the
# two models' folders), device_stages.py (the stages; imported in stage processes only).
# The tests reach STAGES and minilm_folder through this module.
__all__ = ["STAGES", "main", "minilm_folder"]

# Sizes: the GPU run, and the CPU smoke run of the same code (tiny models, few steps).
SIZES = {
    "gpu": {"windows": 1280, "steps": 10, "repeats": 5, "dtypes": DTYPES, "texts": 512,
            "text_batch": 64, "text_repeats": 5, "annotations": 16, "ann_tokens": 200,
            "lm_repeats": 3},
    "smoke": {"windows": 64, "steps": 2, "repeats": 1, "dtypes": ("float32",), "texts": 16,
              "text_batch": 8, "text_repeats": 1, "annotations": 2, "ann_tokens": 4,
              "lm_repeats": 1},
}


def stub_grain() -> None:
    """cotdrive_jax.train imports the input pipeline, which imports grain (a compiled
    wheel the GPU image lacks); the bench feeds batches itself, so where grain is
    missing a stand-in with the one base class the pipeline names at import is enough."""
    try:
        import grain  # noqa: F401  # why: is the real one there? (the stand-in otherwise)
        return
    except Exception:  # missing (ImportError), or a carried wheel that does not load
        pass
    grain = types.ModuleType("grain")
    grain.__doc__ = "stand-in (bench/device): grain is not installed"
    grain.transforms = types.SimpleNamespace(Map=object)
    sys.modules["grain"] = grain


def versions() -> dict:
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
    import jax  # why: after run_stage's JAX_PLATFORMS (jax reads it when imported)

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


def cmd_init(args) -> None:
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
    from cotdrive_jax.text.encoder import shipped_model_dir  # why: as device_models' (JAX)

    src = shipped_model_dir()
    with atomic_dir(args.models / "minilm") as tmp:
        for f in src.iterdir():
            if f.is_file() and f.suffix in (".json", ".txt") and f.name != "data_config.json":
                shutil.copy2(f, tmp / f.name)
    smollm2_skeleton(args.models / "smollm2")
    for sub in ("minilm", "smollm2"):
        files = sorted(p.name for p in (args.models / sub).iterdir())
        print(f"{args.models / sub}: {', '.join(files)}")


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

    # why: the stages import JAX and the package; only now, with JAX_PLATFORMS and the
    # grain stand-in in place
    import device_stages

    fn = {"forecaster": device_stages.stage_forecaster,
          "text_encoder": device_stages.stage_text_encoder,
          "student": device_stages.stage_student}[name]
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
