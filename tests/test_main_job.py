"""The main job end to end on a short SUMO run: scenes -> windows -> TFDS -> PNG -> teacher
text -> forecaster -> a tiny random student LM (SFT, annotations, BERTScore, the table with
student annotations)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cotdrive_jax import main as main_job
from cotdrive_jax.data import pipeline, store
from cotdrive_jax.data.feature_tables import load_features
from cotdrive_jax.data.tasks import LATERAL
from cotdrive_jax.data.tfds_builders import load_tfds_source
from cotdrive_jax.text.dialogue import parse_annotation
from cotdrive_jax.text.jsonl import read_jsonl

pytestmark = pytest.mark.slow
# Few annotated windows: the text stages are tested in full elsewhere.
# The tiny forecaster config, a few steps: training is tested in full in test_train*.py.
ARGS = ["--minutes", "1.5", "--seed", "3", "--text-limit", "10", "--ablation-windows", "6",
        "--config", f"{main_job.CONFIGS / 'sumo_highway.py'}:tiny", "--set", "train.epochs=1",
        "--set", "train.max_steps=6"]



@pytest.fixture(scope="module")
def args(tmp_path_factory):
    """ARGS plus a tiny random llama as the student (the shipped SmolLM2 is too slow for
    the suite: its SFT and annotation are tested in test_lm_*.py)."""
    pytest.importorskip("torch")
    from tests.lm_fixtures import dataset_texts, text_dataset, tiny_llama

    root = tmp_path_factory.mktemp("student")
    _, text = text_dataset(root / "data")
    folder = tiny_llama(root / "tiny_llama", dataset_texts(text))
    return ARGS + ["--student-config", f"{main_job.CONFIGS / 'student_smollm2.py'}:tiny",
                   "--student-set", f"model={folder}", "--student-set", "train.max_steps=2",
                   "--student-set", "data.limit=4", "--student-windows", "3",
                   "--student-max-new-tokens", "12", "--student-batch-size", "4"]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, args):
    wd = tmp_path_factory.mktemp("main_job")
    main_job.main(args + ["--workdir", str(wd)])
    return wd


def test_outputs_complete(workdir):
    assert (workdir / "scenes" / "simulation.json").exists()
    assert sorted(p.name for p in (workdir / "scenes").glob("*.csv")) == [
        "01_recordingMeta.csv", "01_tracks.csv", "01_tracksMeta.csv"]
    meta = store.load_meta(workdir / "windows")
    assert min(meta["counts"].values()) > 0
    png = (workdir / "window.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    # The TFDS build holds exactly the npz windows.
    test = store.load_split(workdir / "windows", "test")
    src = load_tfds_source(workdir / "windows" / "tfds", "test")
    assert len(src) == len(test["lat"])
    for k in ("hist", "fut_valid", "lat", "agent_id"):
        np.testing.assert_array_equal(src[5][k], test[k][5])


def test_lateral_labels_agree_with_geometry(workdir):
    # Simulated lane changes, read back through the highD files: a "left" window's target
    # ends up to the left (-x in the target frame) of where it was, "right" to the right.
    w = {}
    for split in ("train", "val", "test"):
        for k, v in store.load_split(workdir / "windows", split).items():
            w.setdefault(k, []).append(v)
    w = {k: np.concatenate(v) for k, v in w.items()}
    lat = np.array(LATERAL)[w["lat"]]
    full = w["fut_valid"][:, 12]  # 2.6 s ahead is inside the +-4 s label span
    dx = w["fut"][:, 12, 0]
    assert (lat == "left").sum() > 20 and (lat == "right").sum() > 20
    assert np.median(dx[(lat == "left") & full]) < -0.5
    assert np.median(dx[(lat == "right") & full]) > 0.5
    assert abs(np.median(dx[(lat == "keep") & full])) < 0.3


def test_rerun_is_a_no_op_and_loader_works(workdir, args):
    outputs = [workdir / "windows" / "meta.json", workdir / "train" / "summary.json",
               workdir / "student" / "summary.json",
               workdir / "text" / "highway_student" / "test.jsonl"]
    before = [p.stat().st_mtime_ns for p in outputs]
    main_job.main(args + ["--workdir", str(workdir)])
    assert [p.stat().st_mtime_ns for p in outputs] == before
    sim = json.loads((workdir / "scenes" / "simulation.json").read_text())
    assert sim["params"]["seed"] == 3
    loader = pipeline.make_loader(pipeline.ArraySource.from_dir(workdir / "windows", "train"),
                                  batch_size=16, shuffle=True, seed=0)
    batch = next(iter(loader))
    assert batch["hist"].shape == (16, 9, 16, 6) and batch["hist_valid"].dtype == bool


def test_text_stages(workdir):
    text = workdir / "text" / "highway"
    meta = json.loads((text / "meta.json").read_text())
    assert meta["name"] == "Highway-Text" and meta["request"]["teacher"] == "analytic"
    recs = read_jsonl(text / "test.jsonl")
    assert len(recs) == meta["counts"]["test"] == 10
    parse_annotation(recs[0]["annotation"])
    features = load_features(text, "test")
    n_test = store.split_len(workdir / "windows", "test")
    assert features.shape == (n_test, 384)  # row = window index; unannotated rows NaN
    rows = [r["index"] for r in recs]
    assert np.isfinite(features[rows]).all()
    score = json.loads((workdir / "text" / "bertscore_nocot_vs_cot.json").read_text())
    # The ablation annotates windows the CoT teacher annotated: every one of them pairs.
    nocot = [r["index"] for r in read_jsonl(workdir / "text" / "highway_nocot" / "test.jsonl")]
    assert len(nocot) == 6 and set(nocot) <= set(rows)
    assert score["pairs"] == 6 and 0.3 < score["f1"] <= 1.0


def test_forecaster_trained_and_evaluated(workdir):
    summary = json.loads((workdir / "train" / "summary.json").read_text())
    assert summary["request"]["model"]["hidden"] == 16  # the :tiny config
    report = json.loads((workdir / "train" / "eval" / "test.json").read_text())
    assert report["windows"] == store.split_len(workdir / "windows", "test")
    for name in ("model", "constant_velocity"):
        assert all(np.isfinite(report[name][f"rmse_{h}s"]) for h in range(1, 6))
    assert "constant velocity" in report["table"]
    assert report["figures"] and all(p.endswith(".png") for p in report["figures"])


def test_student_stages(workdir):
    sft = json.loads((workdir / "student" / "summary.json").read_text())
    assert sft["step"] == 2 and sft["train_examples"] == 4 and len(sft["val_losses"]) >= 1
    assert (workdir / "student" / "student" / "config.json").exists()  # the HF export
    assert (workdir / "student" / "loss_curves.png").exists()
    text = workdir / "text" / "highway_student"
    meta = json.loads((text / "meta.json").read_text())
    assert meta["counts"]["test"] == 3 and meta["request"]["teacher"].startswith("student:")
    recs = read_jsonl(text / "test.jsonl")
    features = load_features(text, "test")
    assert np.isfinite(features[[r["index"] for r in recs]]).all()
    score = json.loads((workdir / "text" / "bertscore_student_vs_teacher.json").read_text())
    assert score["pairs"] == 3 and score["request"]["pred"] == str(text)
    # The student annotates windows the teacher annotated (3 of its 10, not 3 spread over
    # the whole split, which would mostly miss them), and both rows score those windows.
    teacher_rows = {r["index"] for r in read_jsonl(workdir / "text" / "highway" / "test.jsonl")}
    assert {r["index"] for r in recs} <= teacher_rows
    report = json.loads((workdir / "train" / "eval" / "test_text_sources.json").read_text())
    assert report["windows"] == 3 and len(report["window_indices"]) == 3
    assert set(report["window_indices"]) == {r["index"] for r in recs}
    rows = report["results"]
    teacher, student = (rows[f"CoT-Drive (ours), {n} annotations"] for n in ("teacher",
                                                                             "student"))
    assert teacher["num_windows"] == student["num_windows"] == 3
    assert rows["constant velocity"]["num_windows"] == 3
    # The language input differs (ADE: these 3 windows need not reach 5 s of future).
    assert teacher["ade"] != student["ade"]
    assert "student annotations" in report["table"]


# The tiny main job's numbers for ARGS, recorded before issue 19 reshaped the package (commit
# e0e4ff5). Refactors must not change behaviour: the same seed gives the same windows, the
# same training batches and so the same metrics. The tolerance (1e-3 relative) absorbs
# float-summation order across CPUs (AVX2 vs AVX-512 kernels); a changed seed, batch order,
# loss or label moves these numbers by percents.
PINNED_COUNTS = {"train": 2193, "val": 3660, "test": 2551}
PINNED_TEST = {"rmse_1s": 0.574406, "rmse_2s": 1.510968, "rmse_3s": 2.736794,
               "rmse_4s": 4.191072, "rmse_5s": 5.884061, "rmse_avg": 2.979460,
               "minade_9": 0.693154, "ade": 1.197760, "fde": 2.769479}
PINNED_CV_RMSE_1S = 0.356029
PINNED_STUDENT_VAL_LOSSES = [6.752073, 6.630495, 6.517625]
PINNED_BERTSCORE_NOCOT = 0.949390


def test_metrics_pinned(workdir):
    meta = store.load_meta(workdir / "windows")
    assert meta["counts"] == PINNED_COUNTS
    report = json.loads((workdir / "train" / "eval" / "test.json").read_text())
    got = {k: report["model"][k] for k in PINNED_TEST}
    assert got == pytest.approx(PINNED_TEST, rel=1e-3)
    assert report["constant_velocity"]["rmse_1s"] == pytest.approx(PINNED_CV_RMSE_1S, rel=1e-6)
    sft = json.loads((workdir / "student" / "summary.json").read_text())
    losses = [v["loss"] for v in sft["val_losses"]]
    assert losses == pytest.approx(PINNED_STUDENT_VAL_LOSSES, rel=1e-3)
    score = json.loads((workdir / "text" / "bertscore_nocot_vs_cot.json").read_text())
    assert score["f1"] == pytest.approx(PINNED_BERTSCORE_NOCOT, abs=1e-3)


def test_set_override_types():
    """The main job's --set / --student-set go through config_loader (typed, nearest key)."""
    from cotdrive_jax.config_loader import apply_override as set_override
    from cotdrive_jax.config_loader import load_config

    cfg = load_config(main_job.CONFIGS / "sumo_highway.py")
    set_override(cfg, "train.epochs=3")
    set_override(cfg, "model.use_language=false")
    set_override(cfg, "train.lr=0.01")
    assert (cfg.train.epochs, cfg.model.use_language, cfg.train.lr) == (3, False, 0.01)
    with pytest.raises(ValueError, match="no field 'train.epoch'; did you mean 'train.epochs'"):
        set_override(cfg, "train.epoch=3")
    with pytest.raises(ValueError, match="KEY=VALUE"):
        set_override(cfg, "train.epochs")
    scfg = load_config(f"{main_job.CONFIGS / 'student_smollm2.py'}")
    set_override(scfg, "data.limit=4", "--student-set")  # an unset placeholder field
    set_override(scfg, "model=/some/folder", "--student-set")
    assert (scfg.data.limit, scfg.model) == (4, "/some/folder")
    for bad in ("data.val_limit=true", "data.val_limit=abc", "data.val_limit=1e3"):
        with pytest.raises(ValueError, match="--student-set .*takes a value of type int"):
            set_override(scfg, bad, "--student-set")
