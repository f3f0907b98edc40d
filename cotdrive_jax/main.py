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

Each stage is skipped when its output is complete and was made with the same arguments,
so an interrupted run resumes where it stopped (training resumes from its newest
checkpoint). The student LM joins this job with issue 5.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import time
from pathlib import Path

import numpy as np

log = logging.getLogger("cotdrive_jax.main")
CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def simulate_stage(workdir: Path, *, minutes: float, seed: int, lanes: int) -> Path:
    from cotdrive_jax.data import simulate

    out = workdir / "scenes"
    done = out / "simulation.json"
    if done.exists():
        params = json.loads(done.read_text()).get("params", {})
        if (params.get("minutes"), params.get("seed"), params.get("lanes")) == (
                minutes, seed, lanes):
            log.info("scenes: %s is complete, skipping the simulation", out)
            return out
    table = simulate.run_highway(out, minutes, seed, lanes)
    log.info("scenes: %.0f simulated s in %.1f s wall -> %s", table.meta["simulated_s"],
             table.meta["wall_s"], out)
    return out


def windows_stage(workdir: Path, scenes: Path, *, seed: int) -> tuple[Path, dict]:
    from cotdrive_jax.data.prepare import prepare, summary

    out = workdir / "windows"
    meta = prepare(source="highd", path=scenes, task="highway", out=out, seed=seed)
    summary(meta, out)
    return out, meta


def picture_stage(workdir: Path, windows: Path, meta: dict) -> Path:
    from cotdrive_jax.data import store
    from cotdrive_jax.data.show import save_window_png

    test = store.load_split(windows, "test")
    # Prefer a lane change with neighbours around: the most informative picture.
    score = (test["lat"] != 0) * 100 + test["agent_valid"].sum(1)
    i = int(np.argmax(score))
    path = save_window_png({k: v[i] for k, v in test.items()}, meta, workdir / "window.png")
    log.info("picture: test window %d -> %s", i, path)
    return path


def text_stage(workdir: Path, windows: Path, *, cot: bool, limit: int | None,
               splits: tuple[str, ...] | None = None) -> Path:
    from cotdrive_jax.data.tasks import SPLITS
    from cotdrive_jax.text.build_dataset import build_text_dataset

    out = workdir / "text" / ("highway" if cot else "highway_nocot")
    # force: this is the job's own folder; a changed request (teacher version, limit)
    # rebuilds the annotations, and the content-keyed feature cache beside them is kept.
    meta = build_text_dataset(windows=windows, out=out, teacher_name="analytic", cot=cot,
                              limit=limit, splits=splits or SPLITS, force=True)
    counts = ", ".join(f"{k} {v}" for k, v in meta["counts"].items())
    log.info("text: %s (%s) by %s: %s -> %s", meta["name"], "CoT" if cot else "no CoT",
             meta["request"]["teacher"], counts, out)
    return out


def features_stage(text: Path, *, dtype: str) -> dict:
    from cotdrive_jax.text.encoder import load_text_encoder
    from cotdrive_jax.text.features import encode_dataset

    # bf16 by default: 2.5x the fp32 rate here, features within cosine 0.99998 of fp32
    # (bench/text_encoder.py measures both).
    encoder = load_text_encoder(None, pool="max", dtype=dtype)
    paths = encode_dataset(text, encoder=encoder, pool="max", progress=True)
    log.info("features: %s", ", ".join(f"{k} {v}" for k, v in paths.items()))
    return paths


def bertscore_stage(workdir: Path, cot: Path, nocot: Path) -> dict:
    from cotdrive_jax.io_utils import write_json
    from cotdrive_jax.text.evaluate import bertscore, paired_texts

    out = workdir / "text" / "bertscore_nocot_vs_cot.json"
    request = {"pred": str(nocot), "ref": str(cot),
               "pred_meta": json.loads((nocot / "meta.json").read_text())["request"],
               "ref_meta": json.loads((cot / "meta.json").read_text())["request"]}
    if out.exists() and json.loads(out.read_text()).get("request") == request:
        result = json.loads(out.read_text())
    else:
        ids, cands, refs, _ = paired_texts(pred=nocot, ref=cot, split="test",
                                            skip_unmatched=True)
        result = bertscore(candidates=cands, references=refs)
        result.update(request=request, ids=ids)
        write_json(out, result)
    log.info("BERTScore no-CoT vs CoT annotations, %d test windows (%s, layer %d): "
             "P %.4f R %.4f F1 %.4f -> %s", result["pairs"], Path(result["model"]).parent.name,
             result["num_layers"], result["precision"], result["recall"], result["f1"], out)
    return result


def train_stage(workdir: Path, windows: Path, text: Path, *, config: str,
                overrides: list[str]) -> tuple[Path, dict]:
    """Train the forecaster on the job's windows and Highway-Text features."""
    from cotdrive_jax import train

    cfg = train.load_config(config)
    # Absolute: evaluate and resumed runs read them from config.json, from any cwd.
    cfg.data.windows, cfg.data.text = str(windows.resolve()), str(text.resolve())
    for item in overrides:
        set_override(cfg, item)
    out = workdir / "train"
    done = out / "summary.json"
    if done.exists():
        if json.loads(done.read_text()).get("request") == _request(cfg):
            log.info("train: %s is complete, skipping training", out)
            return out, json.loads(done.read_text())
        # A finished run of another config: this is the job's own folder, start afresh
        # (a killed run has no summary.json and resumes from its checkpoints instead).
        log.info("train: %s was trained with another config; training again", out)
        shutil.rmtree(out)
    summary = train.train_and_evaluate(cfg, out)
    summary["request"] = _request(cfg)
    from cotdrive_jax.io_utils import write_json

    write_json(done, summary)
    return out, summary


def set_override(cfg, item: str) -> None:
    """`"train.epochs=2"`: set a config field, converted to the type of its default."""
    key, sep, value = item.partition("=")
    if not sep:
        raise ValueError(f"--set {item!r}: expected KEY=VALUE")
    *path, leaf = key.strip().split(".")
    node = cfg
    for part in path:
        node = node[part]
    if leaf not in node:
        raise KeyError(f"--set {item!r}: the config has no field {key!r}")
    old = node[leaf]
    if isinstance(old, bool):
        if value.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"--set {item!r}: {key} is a bool (true/false)")
        new = value.lower() in ("true", "1")
    elif isinstance(old, int | float | str):
        new = type(old)(value)
    else:
        raise ValueError(f"--set {item!r}: {key} is a {type(old).__name__}; set its fields")
    node[leaf] = new


def _request(cfg) -> dict:
    return json.loads(cfg.to_json_best_effort())


def evaluate_stage(train_dir: Path) -> dict:
    from cotdrive_jax.evaluate import evaluate

    return evaluate(train_dir, "test")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workdir", default="runs/sumo_highway")
    p.add_argument("--minutes", type=float, default=10.0, help="simulated minutes recorded")
    p.add_argument("--lanes", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--text-limit", type=int, default=None,
                   help="annotate and encode at most N windows per split (default: all)")
    p.add_argument("--ablation-windows", type=int, default=300,
                   help="test windows annotated without CoT for the BERTScore comparison")
    p.add_argument("--encoder-dtype", default="bfloat16", choices=("bfloat16", "float32"))
    p.add_argument("--config", default=str(CONFIGS / "sumo_highway.py"),
                   help="forecaster config file[:args] (default configs/sumo_highway.py)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. --set train.epochs=1 (repeatable)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    workdir = Path(args.workdir)
    t0 = time.perf_counter()
    scenes = simulate_stage(workdir, minutes=args.minutes, seed=args.seed, lanes=args.lanes)
    windows, meta = windows_stage(workdir, scenes, seed=args.seed)
    png = picture_stage(workdir, windows, meta)
    text = text_stage(workdir, windows, cot=True, limit=args.text_limit)
    features_stage(text, dtype=args.encoder_dtype)
    nocot = text_stage(workdir, windows, cot=False, limit=args.ablation_windows,
                       splits=("test",))
    score = bertscore_stage(workdir, text, nocot)
    train_dir, _ = train_stage(workdir, windows, text, config=args.config, overrides=args.set)
    report = evaluate_stage(train_dir)
    print(f"done in {time.perf_counter() - t0:.0f} s: scenes {scenes}, windows and TFDS "
          f"build {windows}, picture {png}, Highway-Text and features {text}, no-CoT "
          f"BERTScore F1 {score['f1']:.4f} vs CoT; forecaster {train_dir}, test table "
          f"{train_dir / 'eval' / 'test.json'}:")
    print(report["table"])


if __name__ == "__main__":
    main()
