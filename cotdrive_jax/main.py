"""The main job on the embedded default, end to end:

    python -m cotdrive_jax.main --workdir runs/sumo_highway

1. simulate SUMO highway scenes (highD format)      -> WORKDIR/scenes/
2. read them back, cut labelled windows, TFDS build -> WORKDIR/windows/
3. draw a test window with a lane change            -> WORKDIR/window.png
4. Highway-Text: offline CoT teacher annotations    -> WORKDIR/text/highway/
5. text-encoder features of those annotations      -> WORKDIR/text/highway/features/
6. the no-CoT ablation on test windows and its
   BERTScore against the CoT annotations            -> WORKDIR/text/bertscore_nocot_vs_cot.json

Each stage is skipped when its output is complete and was made with the same arguments,
so an interrupted run resumes where it stopped. Later stages (student LM, training,
evaluation) join this job as they land.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

log = logging.getLogger("cotdrive_jax.main")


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
    print(f"done in {time.perf_counter() - t0:.0f} s: scenes {scenes}, windows and TFDS "
          f"build {windows}, picture {png}, Highway-Text and features {text}, no-CoT "
          f"BERTScore F1 {score['f1']:.4f} vs CoT")


if __name__ == "__main__":
    main()
