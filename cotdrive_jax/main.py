"""The main job on the embedded default, end to end:

    python -m cotdrive_jax.main --workdir runs/sumo_highway

1. simulate SUMO highway scenes (highD format)      -> WORKDIR/scenes/
2. read them back, cut labelled windows, TFDS build -> WORKDIR/windows/
3. draw a test window with a lane change            -> WORKDIR/window.png
4. Highway-Text: offline CoT teacher annotations    -> WORKDIR/text/highway/
5. text-encoder features of those annotations      -> WORKDIR/text/highway/features/
6. the no-CoT ablation on test windows and its
   BERTScore against the CoT annotations            -> WORKDIR/text/bertscore_nocot_vs_cot.json
7. train the forecaster, configs/sumo_highway.py    -> WORKDIR/train/
8. test table vs constant velocity, figures         -> WORKDIR/train/eval/
9. stage-1 SFT of the student LM (the shipped
   SmolLM2-135M-Instruct) on Highway-Text, a CPU
   budget of configs/student_smollm2.py:main_job    -> WORKDIR/student/
10. the student annotates test windows, features    -> WORKDIR/text/highway_student/
11. BERTScore of the student vs the teacher         -> WORKDIR/text/bertscore_student_*.json
12. the forecaster's test table with student
    annotations beside the teacher-annotated one,
    on the windows both annotate                    -> WORKDIR/train/eval/test_text_sources.json

Each stage is skipped when its output is complete and was made with the same arguments,
so an interrupted run resumes where it stopped (training and SFT resume from their newest
checkpoints). As in the paper, the forecaster trains on the teacher's annotations and
meets the student's at test time.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from cotdrive_jax import cli_logging, config_loader, host_memory, train
from cotdrive_jax.data import simulate, store
from cotdrive_jax.data.prepare import prepare, summary
from cotdrive_jax.data.show import save_window_png
from cotdrive_jax.data.tasks import SPLITS
from cotdrive_jax.dtypes import CHOICES as DTYPE_CHOICES
from cotdrive_jax.evaluate import evaluate, evaluate_text_sources
from cotdrive_jax.io_utils import write_json
from cotdrive_jax.lm import finetune
from cotdrive_jax.lm.annotate import annotate_windows
from cotdrive_jax.text.build_dataset import build_text_dataset
from cotdrive_jax.text.encoder import load_text_encoder
from cotdrive_jax.text.evaluate import bertscore, paired_texts
from cotdrive_jax.text.features import encode_dataset
from cotdrive_jax.text.jsonl import read_jsonl

log = logging.getLogger("cotdrive_jax.main")
# Windows annotated and encoded per split by default. Encoding is the job's costliest stage
# on a CPU without native bf16 (MiniLM ~15 texts/s in float32 on 2 AVX2 cores, every text
# distinct): 700 per split keep the whole job within 20 minutes there. The forecaster
# still trains and is tested on every window; windows without an annotation have no
# language input (text_valid False), and the report gives the annotated fraction.
TEXT_LIMIT = 700
CONFIGS = config_loader.configs_dir()  # the packaged configs (the repo's configs/)


def simulate_stage(workdir: Path, *, minutes: float, seed: int, lanes: int) -> Path:
    out = workdir / "scenes"
    done = out / "simulation.json"
    if done.exists():
        params = json.loads(done.read_text()).get("params", {})
        if (params.get("minutes"), params.get("seed"), params.get("lanes"),
                params.get("both_directions", False)) == (minutes, seed, lanes, True):
            log.info("scenes: %s is complete, skipping the simulation", out)
            return out
    table = simulate.run_highway(out, minutes, seed, lanes)
    log.info("scenes: %.0f simulated s in %.1f s wall -> %s", table.meta["simulated_s"],
             table.meta["wall_s"], out)
    return out


def windows_stage(workdir: Path, scenes: Path, *, seed: int) -> tuple[Path, dict]:
    out = workdir / "windows"
    meta = prepare(source="highd", path=scenes, task="highway", out=out, seed=seed)
    summary(meta, out)
    return out, meta


def picture_stage(workdir: Path, windows: Path, meta: dict) -> Path:
    test = store.load_split(windows, "test")
    # Prefer a lane change with neighbours around: the most informative picture.
    score = (test["lat"] != 0) * 100 + test["agent_valid"].sum(1)
    i = int(np.argmax(score))
    path = save_window_png({k: v[i] for k, v in test.items()}, meta, workdir / "window.png")
    log.info("picture: test window %d -> %s", i, path)
    return path


def text_stage(workdir: Path, windows: Path, *, cot: bool, limit: int | None,
               splits: tuple[str, ...] | None = None,
               among: dict[str, list[int]] | None = None) -> Path:

    out = workdir / "text" / ("highway" if cot else "highway_nocot")
    # force: this is the job's own folder; a changed request (teacher version, limit)
    # rebuilds the annotations, and the content-keyed feature cache beside them is kept.
    meta = build_text_dataset(windows=windows, out=out, teacher_name="analytic", cot=cot,
                              limit=limit, splits=splits or SPLITS, force=True, among=among)
    counts = ", ".join(f"{k} {v}" for k, v in meta["counts"].items())
    log.info("text: %s (%s) by %s: %s -> %s", meta["name"], "CoT" if cot else "no CoT",
             meta["request"]["teacher"], counts, out)
    return out


def features_stage(text: Path, *, dtype: str, splits: tuple[str, ...] | None = None) -> dict:
    # dtype auto: bf16 where it is native (2.5x the fp32 rate there, features within cosine
    # 0.99998 of fp32), float32 where bf16 would be emulated (bench/text_encoder.py).
    encoder = load_text_encoder(None, pool="max", dtype=dtype)
    paths = encode_dataset(text, encoder=encoder, pool="max", progress=True,
                           **({"splits": splits} if splits else {}))
    log.info("features: %s", ", ".join(f"{k} {v}" for k, v in paths.items()))
    return paths


def bertscore_stage(out: Path, pred: Path, ref: Path, *, label: str) -> dict:
    """BERTScore of `pred`'s test annotations against `ref`'s (paired by window id)."""

    request = {"pred": str(pred), "ref": str(ref),
               "pred_meta": json.loads((pred / "meta.json").read_text())["request"],
               "ref_meta": json.loads((ref / "meta.json").read_text())["request"]}
    if out.exists() and json.loads(out.read_text()).get("request") == request:
        result = json.loads(out.read_text())
    else:
        ids, cands, refs, _ = paired_texts(pred=pred, ref=ref, split="test",
                                            skip_unmatched=True)
        result = bertscore(candidates=cands, references=refs, progress=True)
        result.update(request=request, ids=ids)
        write_json(out, result)
    log.info("BERTScore %s, %d test windows (%s, layer %d): P %.4f R %.4f F1 %.4f -> %s",
             label, result["pairs"], Path(result["model"]).parent.name, result["num_layers"],
             result["precision"], result["recall"], result["f1"], out)
    return result


def train_stage(workdir: Path, windows: Path, text: Path, *, config: str,
                overrides: list[str]) -> tuple[Path, dict]:
    """Train the forecaster on the job's windows and Highway-Text features."""

    cfg = config_loader.load_config(config)
    # Absolute: evaluate and resumed runs read them from config.json, from any cwd.
    cfg.data.windows, cfg.data.text = str(windows.resolve()), str(text.resolve())
    config_loader.apply_overrides(cfg, overrides)
    out = workdir / "train"
    request = {**_request(cfg), "text_request": _text_request(text)}  # text rebuilt in place
    done = out / "summary.json"
    if done.exists():
        if json.loads(done.read_text()).get("request") == request:
            log.info("train: %s is complete, skipping training", out)
            return out, json.loads(done.read_text())
        # A finished run of another config: this is the job's own folder, start afresh
        # (a killed run has no summary.json and resumes from its checkpoints instead).
        log.info("train: %s was trained with another config; training again", out)
        shutil.rmtree(out)
    summary = train.train_and_evaluate(cfg, out)
    summary["request"] = request

    write_json(done, summary)
    return out, summary


def _request(cfg) -> dict:
    return json.loads(cfg.to_json_best_effort())


def _text_request(text: Path) -> dict:
    """What a text dataset was built from (its meta.json request)."""
    return json.loads((text / "meta.json").read_text())["request"]


def evaluate_stage(train_dir: Path) -> dict:
    return evaluate(train_dir, "test")


def student_stage(workdir: Path, text: Path, *, config: str, overrides: list[str]
                  ) -> tuple[Path, dict]:
    """Stage-1 SFT of the student LM on the job's Highway-Text (lm.finetune)."""

    cfg = config_loader.load_config(config)
    cfg.data.dataset = str(text.resolve())
    config_loader.apply_overrides(cfg, overrides, "--student-set")
    out = workdir / "student"
    # The config and the teacher dataset's own request: Highway-Text is rebuilt in place
    # when --text-limit or the teacher changes, and a student of the old text is stale.
    request = {"config": json.loads(cfg.to_json()), "text": _text_request(text)}
    marker = out / "job_request.json"
    if out.exists() and (not marker.exists() or json.loads(marker.read_text()) != request):
        # The job's own folder, fine-tuned with another config or text: start afresh (a
        # killed run of this request has the same marker and resumes).
        log.info("student: %s was fine-tuned with another config or text; fine-tuning "
                 "again", out)
        shutil.rmtree(out)
    if (out / "summary.json").exists():
        log.info("student: %s is complete, skipping the fine-tuning", out)
        return out / finetune.STUDENT_DIR, json.loads((out / "summary.json").read_text())

    write_json(marker, request)  # before training: what a resumed run must match
    summary = finetune.train(cfg, out)
    log.info("student: %d SFT steps in %.0f s, train loss %.3f, val loss %s -> %s",
             summary["steps_run"], summary["seconds"], summary["final_train_loss"] or 0,
             " -> ".join(f"{v['loss']:.3f}" for v in summary["val_losses"]) or "-",
             summary.get("student"))
    return out / finetune.STUDENT_DIR, summary


def student_text_stage(workdir: Path, windows: Path, student: Path, teacher: Path, *,
                       limit: int, max_new_tokens: int, batch_size: int, encoder_dtype: str,
                       dtype: str = "auto", weights: str = "float") -> tuple[Path, dict]:
    """The student's annotations of `limit` test windows and their text features, in the
    text-dataset layout (lm.annotate). The windows are spread over those the teacher
    annotated (all of them unless --text-limit), so the two can be compared."""

    out = workdir / "text" / "highway_student"
    annotated = annotated_indices(teacher, "test")
    meta = annotate_windows(student=student, windows=windows, out=out, splits=("test",),
                            limit=limit, batch_size=batch_size, max_new_tokens=max_new_tokens,
                            dtype=dtype, weights=weights, force=True,
                            among={"test": annotated})
    parsed = meta["counts"]["test"] - meta["failed"].get("test", 0)
    log.info("student text: %d test windows, %d parse as annotations, %s annotations/s -> %s",
             meta["counts"]["test"], parsed, meta["annotations_per_s"], out)
    features_stage(out, dtype=encoder_dtype, splits=("test",))
    return out, meta


def annotated_indices(text: Path, split: str) -> list[int]:
    """Window indices of a text dataset's `split` records."""

    return [r["index"] for r in read_jsonl(text / f"{split}.jsonl")]


def text_sources_stage(train_dir: Path, *, teacher: Path, student: Path) -> dict:
    return evaluate_text_sources(train_dir, {"teacher": teacher, "student": student},
                                 print_table=False)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workdir", default="runs/sumo_highway")
    p.add_argument("--minutes", type=float, default=5.0,
                   help="simulated minutes recorded (both carriageways: ~6,000 windows "
                        "a minute)")
    p.add_argument("--lanes", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--text-limit", type=int, default=TEXT_LIMIT,
                   help=f"annotate and encode N windows per split, spread over it (default "
                        f"{TEXT_LIMIT}: the 2-core budget; 0 = every window)")
    p.add_argument("--ablation-windows", type=int, default=300,
                   help="test windows annotated without CoT for the BERTScore comparison")
    p.add_argument("--encoder-dtype", default="auto", choices=DTYPE_CHOICES,
                   help="text encoder dtype (auto: bf16 where the machine has native bf16)")
    p.add_argument("--student-dtype", default="auto", choices=DTYPE_CHOICES,
                   help="the student's annotation dtype (auto: as --encoder-dtype)")
    p.add_argument("--student-weights", default="float", choices=("float", "int8"),
                   help="int8: the student annotates with int8 weight-only matrices "
                        "(cotdrive_jax.lm.int8; ~2x faster decoding on an AVX2 CPU)")
    config_loader.add_config_flags(p, default="sumo_highway", what="forecaster config")
    config_loader.add_config_flags(p, flag="--student-config", set_flag="--student-set",
                                   default="student_smollm2:main_job",
                                   what="student SFT config")
    p.add_argument("--student-windows", type=int, default=8,
                   help="test windows the student annotates (spread over those the teacher "
                        "annotated; 16 at --student-batch-size 16 is the paper's 16-scene "
                        "measure, ~2x the time of the default on a 2-core CPU)")
    p.add_argument("--student-max-new-tokens", type=int, default=300,
                   help="generation budget per annotation (teacher answers: ~230-260 tokens)")
    p.add_argument("--student-batch-size", type=int, default=8)
    argv = config_loader.dotted_flags(sys.argv[1:] if argv is None else argv)
    args = p.parse_args(config_loader.dotted_flags(argv, "--student-config", "--student-set"))
    cli_logging.setup()
    host_memory.keep_freed_memory()  # before JAX's thread pool starts
    workdir = Path(args.workdir)
    t0 = time.perf_counter()
    scenes = simulate_stage(workdir, minutes=args.minutes, seed=args.seed, lanes=args.lanes)
    windows, meta = windows_stage(workdir, scenes, seed=args.seed)
    png = picture_stage(workdir, windows, meta)
    text = text_stage(workdir, windows, cot=True, limit=args.text_limit or None)
    features_stage(text, dtype=args.encoder_dtype)
    # The no-CoT ablation annotates windows the CoT teacher annotated, so all of them pair.
    nocot = text_stage(workdir, windows, cot=False, limit=args.ablation_windows,
                       splits=("test",), among={"test": annotated_indices(text, "test")})
    score = bertscore_stage(workdir / "text" / "bertscore_nocot_vs_cot.json", nocot, text,
                            label="no-CoT vs CoT annotations")
    train_dir, _ = train_stage(workdir, windows, text, config=args.config, overrides=args.set)
    report = evaluate_stage(train_dir)
    student, sft = student_stage(workdir, text, config=args.student_config,
                                 overrides=args.student_set)
    student_text, smeta = student_text_stage(
        workdir, windows, student, text, limit=args.student_windows,
        max_new_tokens=args.student_max_new_tokens, batch_size=args.student_batch_size,
        encoder_dtype=args.encoder_dtype, dtype=args.student_dtype,
        weights=args.student_weights)
    sscore = bertscore_stage(workdir / "text" / "bertscore_student_vs_teacher.json",
                             student_text, text, label="student vs teacher annotations")
    sources = text_sources_stage(train_dir, teacher=text, student=student_text)
    parsed = smeta["counts"]["test"] - smeta["failed"].get("test", 0)
    print(f"done in {time.perf_counter() - t0:.0f} s: scenes {scenes}, windows and TFDS "
          f"build {windows}, picture {png}, Highway-Text and features {text}, no-CoT "
          f"BERTScore F1 {score['f1']:.4f} vs CoT; forecaster {train_dir}, test table "
          f"{train_dir / 'eval' / 'test.json'}:")
    print(report["table"])
    val = " -> ".join(f"{v['loss']:.3f}" for v in sft["val_losses"]) or "-"
    print(f"\nstudent {student}: {sft['step']} SFT steps (val loss {val}); annotated "
          f"{smeta['counts']['test']} test windows ({parsed} parse as annotations, "
          f"{smeta['annotations_per_s']} annotations/s) -> {student_text}; BERTScore vs the "
          f"teacher P {sscore['precision']:.4f} R {sscore['recall']:.4f} F1 "
          f"{sscore['f1']:.4f}. Forecaster on the {sources['windows']} test windows both "
          f"annotate ({train_dir / 'eval' / 'test_text_sources.json'}):")
    print(sources["table"])


if __name__ == "__main__":
    main()
