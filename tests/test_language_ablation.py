"""The language ablation's pieces: parsed-field features, the linear probe, the launcher."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.optimize

from cotdrive_jax.data import store
from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL
from cotdrive_jax.text import features as F
from cotdrive_jax.text import field_features as FF
from cotdrive_jax.text import probe as P
from cotdrive_jax.text.build_dataset import build_text_dataset
from cotdrive_jax.text.dialogue import annotation_maneuver, annotation_risk
from tests.fake_encoder import FakeEncoder
from tests.fixtures import load_script
from tests.window_fixtures import small_task, write_prepared

REPO = Path(__file__).resolve().parents[1]


def _launcher():
    return load_script(REPO / "launch" / "language_ablation.py", "language_ablation")


@pytest.fixture(scope="module")
def annotated(tmp_path_factory):
    """(windows, text folder) of analytic-teacher annotations of random windows."""
    root = tmp_path_factory.mktemp("ablation")
    windows = write_prepared(root / "windows", small_task(fut_steps=25),  # 1-5 s Future
                             {"train": 24, "val": 8, "test": 10})
    text = root / "text"
    build_text_dataset(windows=windows, out=text, progress=False)
    return windows, text


def _records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_fields_say_what_the_annotation_says(annotated, tmp_path):
    _, src = annotated
    text = tmp_path / "text"
    text.mkdir()
    for split in ("train", "val", "test"):
        recs = _records(src / f"{split}.jsonl")
        if split == "test":
            recs[3]["annotation"] = "Scene: garbled, no fields"  # a student's bad answer
        (text / f"{split}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    stats = FF.encode_fields(text)
    assert stats["splits"]["test"] == {"rows": 10, "unparsed": 1, "annotated": 9}
    mean, std = np.array(stats["mean"]), np.array(stats["std"])
    names = stats["fields"]
    train = F.load_features(text, "train", slug=FF.SLUG)
    assert train.shape == (24, len(names)) and train.dtype == np.float32
    moving = np.array(stats["std"]) > 1e-3
    np.testing.assert_allclose(train.mean(0)[moving], 0, atol=1e-5)  # train-standardised
    test = F.load_features(text, "test", slug=FF.SLUG)
    assert np.isnan(test[3]).all() and np.isfinite(np.delete(test, 3, 0)).all()
    for i, rec in enumerate(_records(text / "test.jsonl")):
        if i == 3:
            continue
        raw = test[i] * std + mean
        lat, lon = annotation_maneuver(rec["annotation"])
        assert LATERAL[int(np.argmax(raw[0:3]))] == lat
        assert LONGITUDINAL[int(np.argmax(raw[3:6]))] == lon
        assert FF.RISK_LEVELS[int(np.argmax(raw[6:9]))] == annotation_risk(rec["annotation"])
        vec, _ = FF.annotation_vector(rec["annotation"])
        np.testing.assert_allclose(raw, vec, rtol=1e-4, atol=1e-3)
    assert names[:3] == ["lat_keep", "lat_left", "lat_right"]
    assert names[-2:] == ["future_x_5s", "future_y_5s"]


def test_logistic_gradient_matches_finite_differences():
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(30, 4)), rng.integers(0, 3, 30)
    weight = np.full(30, 1 / 30)
    theta = rng.normal(size=4 * 3 + 3)
    err = scipy.optimize.check_grad(lambda t: P.logistic_loss(t, x, np.eye(3)[y], weight,
                                                              0.1)[0],
                                    lambda t: P.logistic_loss(t, x, np.eye(3)[y], weight,
                                                              0.1)[1], theta)
    assert err < 1e-5


def test_probe_finds_what_the_features_carry(tmp_path):
    """Features that encode the lateral label score near 1 on it and near chance on the
    (independent) longitudinal one; the random history knows neither."""
    windows = write_prepared(tmp_path / "w", small_task(), {"train": 300, "val": 5,
                                                             "test": 200})
    text = tmp_path / "t"
    rng = np.random.default_rng(1)
    for split in ("train", "test"):
        lat = np.asarray(store.load_split(windows, split)["lat"])
        table = np.eye(3, dtype=np.float32)[lat] + 0.1 * rng.normal(size=(len(lat), 3))
        table[5] = np.nan  # unannotated: left out of every input
        (text / "features" / "onehot").mkdir(parents=True, exist_ok=True)
        np.save(text / "features" / "onehot" / f"{split}.npy", table.astype(np.float32))
    res = P.probe(windows, text)
    assert res["windows"] == {"train": 299, "test": 199}
    assert 0 < res["mean_pairwise_cosine"] < 1
    assert res["lat"]["F_s"]["balanced_accuracy"] > 0.95
    assert res["lat"]["both"]["balanced_accuracy"] > 0.9
    assert res["lat"]["history"]["balanced_accuracy"] < 0.6
    assert res["lon"]["F_s"]["balanced_accuracy"] < 0.6
    md = P.format_probe({"onehot": res})
    assert "| onehot | lat |" in md and "| onehot | lon |" in md


def test_summary_means_spreads_and_gain():
    la = _launcher()
    cols = [("rmse_1s", "1 s"), ("rmse_avg", "AVG")]
    reports = {"no_language": [{"rmse_1s": 1.0, "rmse_avg": 2.0},
                               {"rmse_1s": 1.2, "rmse_avg": 2.2}],
               "map_teacher": [{"rmse_1s": 0.8, "rmse_avg": 1.6},
                               {"rmse_1s": 0.8, "rmse_avg": 1.7}],
               "history_teacher": [{"rmse_1s": 1.1, "rmse_avg": 2.0},
                                   {"rmse_1s": 1.1, "rmse_avg": 2.1}]}
    s = la.summarise(reports, cols)
    assert s["no_language"]["rmse_avg"]["mean"] == pytest.approx(2.1)
    assert s["no_language"]["rmse_avg"]["std"] == pytest.approx(np.std([2.0, 2.2], ddof=1),
                                                                abs=1e-4)
    gain = s["map_teacher"]["gain_vs_no_language"]
    assert gain["avg_rmse_fraction"] == pytest.approx((2.1 - 1.65) / 2.1, abs=1e-4)
    assert gain["beyond_seed_spread"]
    assert s["history_teacher"]["gain_vs_no_language"]["beyond_seed_spread"] is False
    one = la.summarise({"no_language": reports["no_language"][:1],
                        "map_teacher": reports["map_teacher"][:1]}, cols)
    assert one["map_teacher"]["gain_vs_no_language"]["beyond_seed_spread"] is None
    assert "(no spread: 1 seed)" in la.markdown(one, cols, {}, {})
    text = la.markdown(s, cols, {"rmse_1s": 1.5, "rmse_avg": 3.0}, {})
    assert "(beyond spread)" in text and "(within spread)" in text
    assert "constant velocity" in text


def test_variants_train_on_the_right_inputs(tmp_path):
    la = _launcher()
    texts = {"text_map": tmp_path / "m", "text_history": tmp_path / "h"}
    for t in texts.values():
        (t / "features" / "enc-max").mkdir(parents=True)
        (t / "features" / "enc-max" / "features.json").write_text("{}")
    (texts["text_map"] / "features" / FF.SLUG).mkdir()
    w = tmp_path / "w"
    o = {v: la.overrides(v, w, texts, 2, 8) for v in la.VARIANTS}
    assert o["no_language"]["model.use_language"] is False
    assert o["no_language"]["language.source"] == "none"
    assert o["history_teacher"]["data.text"] == str(texts["text_history"])
    assert o["map_teacher"]["data.feature_slug"] == "enc-max"
    assert o["map_teacher_fields"]["data.text"] == str(texts["text_map"])
    assert o["map_teacher_fields"]["data.feature_slug"] == FF.SLUG
    assert all(x["seed"] == 2 and x["train.epochs"] == 8 and x["data.windows"] == str(w)
               for x in o.values())


def test_launcher_end_to_end_and_resumes(annotated, tmp_path):
    """One variant, one seed, two steps (the suite's time; the summary over variants and
    seeds is tested above): the table, the JSON, then a rerun that reuses every step."""
    la = _launcher()
    windows, src = annotated
    work = tmp_path / "work"
    dst = work / "text_map"  # the only text the fields variant needs: none is built
    dst.mkdir(parents=True)
    for split in ("train", "val", "test"):
        (dst / f"{split}.jsonl").write_bytes((src / f"{split}.jsonl").read_bytes())
    F.encode_dataset(dst, encoder=FakeEncoder(), progress=False)
    out = tmp_path / "ablation.json"
    argv = ["--windows", str(windows), "--workdir", str(work), "--config",
            "configs/ngsim.py:tiny", "--seeds", "1", "--epochs", "1",
            "--variants", "map_teacher_fields", "--set", "train.max_steps=2",
            "--json", str(out)]
    assert la.main(argv) == 0
    res = json.loads(out.read_text())
    assert set(res["summary"]) == {"map_teacher_fields"}
    assert res["summary"]["map_teacher_fields"]["rmse_avg"]["mean"] > 0
    assert set(res["probe"]) == {"map_teacher (fields)"}  # the variants' tables only
    assert not (work / "text_history").exists()
    cfg = json.loads((work / "map_teacher_fields.seed0" / "config.json").read_text())
    assert cfg["data"]["feature_slug"] == FF.SLUG and cfg["model"]["text_dim"] == 19
    assert "| map_teacher_fields" in (work / "ablation.md").read_text()
    assert la.main(argv) == 0  # everything reused
    assert {r["status"] for r in json.loads(out.read_text())["runs"]} == {"reused"}


def test_mean_pairwise_cosine_is_the_mean_over_distinct_pairs():
    x = np.random.default_rng(3).normal(size=(40, 5))
    u = x / np.linalg.norm(x, axis=1, keepdims=True)
    want = ((u @ u.T).sum() - 40) / (40 * 39)
    assert P.mean_pairwise_cosine(x) == pytest.approx(want, abs=1e-4)
    assert P.mean_pairwise_cosine(np.ones((10, 3)) + 1e-9) == pytest.approx(1.0)
