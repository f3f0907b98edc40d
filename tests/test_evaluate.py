"""The evaluation CLI: table next to constant velocity, JSON, PNGs.

On the session's one-epoch tiny run (the tiny_trained fixture of tests/conftest.py): the
tests here write under its workdir/eval only.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.train_fixtures import COUNTS


def test_evaluate_cli_table_json_png(tiny_trained, capsys):
    from cotdrive_jax import evaluate

    data, work = tiny_trained
    evaluate.main(["--workdir", str(work), "--figures", "2"])
    out = capsys.readouterr().out
    assert "| CoT-Drive (ours)" in out and "| constant velocity" in out
    assert "| 1 s" in out and "| 2 s" in out and "AVG" in out and "minADE_" in out
    report = json.loads((work / "eval" / "test.json").read_text())
    assert report["checkpoint"] == "best" and report["windows"] == COUNTS["test"]
    for name in ("model", "constant_velocity"):
        assert report[name]["num_windows"] == COUNTS["test"]
        assert np.isfinite(report[name]["rmse_avg"])
    pngs = sorted((work / "eval").glob("test_window*.png"))
    assert len(pngs) == 2 and all(p.read_bytes()[:4] == b"\x89PNG" for p in pngs)


def test_constant_velocity_through_the_same_metrics(tiny_trained):
    from cotdrive_jax import evaluate
    from cotdrive_jax.baselines import constant_velocity
    from cotdrive_jax.data import forecast_inputs
    from cotdrive_jax.metrics import ForecastMetrics

    data, work = tiny_trained
    report = evaluate.evaluate(work, "val", which="latest", figures=0, print_table=False)
    assert report["checkpoint"] == "latest"
    arr = forecast_inputs.forecast_arrays(data / "windows", data / "text", "val")
    task = forecast_inputs.task_of(data / "windows")
    m = ForecastMetrics(task)
    cv = constant_velocity(hist=arr["hist"], hist_valid=arr["hist_valid"],
                           fut_steps=task.fut_steps, dt=task.dt)
    m.update(pred=cv, fut=arr["fut"], fut_valid=arr["fut_valid"], agent_type=arr["agent_type"])
    want = m.result()
    for k in ("rmse_1s", "rmse_2s", "rmse_avg", "ade", "fde"):
        assert report["constant_velocity"][k] == pytest.approx(want[k], rel=1e-6)


def test_evaluate_needs_a_trained_workdir(tmp_path):
    from cotdrive_jax import evaluate

    with pytest.raises(SystemExit):
        evaluate.main(["--workdir", str(tmp_path)])


def test_text_sources_share_the_windows_every_source_annotates(tiny_trained, tmp_path):
    import shutil

    from cotdrive_jax import evaluate

    data, work = tiny_trained
    partial = tmp_path / "partial"
    shutil.copytree(data / "text", partial)
    (table,) = (partial / "features").glob("*/test.npy")
    feat = np.load(table)
    keep = np.isfinite(feat).all(1)
    keep[::2] = False  # this source annotates every other window only
    feat[~keep] = np.nan
    np.save(table, feat)
    report = evaluate.evaluate_text_sources(work, {"full": data / "text", "partial": partial},
                                            print_table=False)
    assert report["window_indices"] == np.flatnonzero(keep).tolist()
    full, part = (report["results"][f"CoT-Drive (ours), {n} annotations"]
                  for n in ("full", "partial"))
    # Same windows, same features there: the two rows are the same numbers.
    assert full["num_windows"] == part["num_windows"] == keep.sum()
    assert full["rmse_avg"] == pytest.approx(part["rmse_avg"], rel=1e-6)
    assert report["results"]["constant velocity"]["num_windows"] == keep.sum()
    assert (work / "eval" / "test_text_sources.json").exists()
    feat[:] = np.nan
    np.save(table, feat)
    with pytest.raises(ValueError, match="no test window is annotated by every source"):
        evaluate.evaluate_text_sources(work, {"full": data / "text", "none": partial},
                                       print_table=False)
