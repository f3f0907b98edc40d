"""Training: overfitting, determinism, NaN stop, kill -9 and resume, data joining.

Tiny configs on small generated windows (tests/train_fixtures.py); text features are
random arrays in the layout text.features.load_features reads. Compiled programs are shared
between tests (and their subprocesses) through jax's persistent compilation cache in a
temporary folder (the compile_cache fixture of tests/conftest.py).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from tests.train_fixtures import (
    CONFIG,
    COUNTS,
    REPO,
    TEXT_DIM,
    child_env,
    make_data,
    rows,
    tiny_config,
)


# ------------------------------------------------------------------------ data joining
def test_forecast_arrays_join_text(train_data):
    from cotdrive_jax.data import forecast_inputs

    data = train_data
    arr = forecast_inputs.forecast_arrays(data / "windows", data / "text", "train")
    n = COUNTS["train"]
    assert arr["text_feat"].shape == (n, TEXT_DIM) and arr["text_feat"].dtype == np.float32
    want = np.ones(n, bool)
    want[1] = False  # the NaN row
    want[-2:] = False  # past the end of the table
    np.testing.assert_array_equal(arr["text_valid"], want)
    assert np.isfinite(arr["text_feat"]).all() and not arr["text_feat"][~want].any()
    assert set(arr) == {*forecast_inputs.MODEL_FIELDS, *forecast_inputs.TEXT_FIELDS}
    padded, real = forecast_inputs.pad_batch({k: v[:3] for k, v in arr.items()}, 8)
    assert real == 3 and len(padded["hist"]) == 8
    np.testing.assert_array_equal(padded["lat"][3:6], arr["lat"][:3])


def test_split_without_features_is_unannotated(tmp_path):
    from cotdrive_jax.data import forecast_inputs

    data = make_data(tmp_path)
    (data / "text" / "features" / "fake-encoder-max" / "val.npy").unlink()
    arr = forecast_inputs.forecast_arrays(data / "windows", data / "text", "val")
    assert arr["text_feat"].shape == (COUNTS["val"], TEXT_DIM) and not arr["text_valid"].any()
    for f in (data / "text" / "features" / "fake-encoder-max").glob("*.npy"):
        f.unlink()
    with pytest.raises(FileNotFoundError, match="no features for split"):
        forecast_inputs.forecast_arrays(data / "windows", data / "text", "val")


def test_train_features_and_slug_are_required(tmp_path):
    from cotdrive_jax.data import forecast_inputs

    data = make_data(tmp_path)
    with pytest.raises(FileNotFoundError, match="feature_slug='typo'.*fake-encoder-max"):
        forecast_inputs.forecast_arrays(data / "windows", data / "text", "val", slug="typo")
    # No train features would silently train the no-language ablation: an error instead.
    (data / "text" / "features" / "fake-encoder-max" / "train.npy").unlink()
    with pytest.raises(FileNotFoundError, match="no features for split 'train'"):
        forecast_inputs.forecast_arrays(data / "windows", data / "text", "train")


def test_missing_folders_named(tmp_path, train_data):
    from cotdrive_jax.train import train_and_evaluate

    c = tiny_config(train_data)
    c.data.windows = str(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="(?s)nowhere.*cotdrive_jax.data.prepare"):
        train_and_evaluate(c, tmp_path / "w")
    c = tiny_config(train_data, **{"language.source": "student"})
    with pytest.raises(ValueError, match="student_text"):
        train_and_evaluate(c, tmp_path / "w")


# ---------------------------------------------------------------- overfit, determinism
def test_tiny_overfits_a_handful_of_windows(tmp_path, compile_cache):
    from cotdrive_jax.train import train_and_evaluate

    data = make_data(tmp_path / "d", {"train": 8, "val": 8, "test": 8}, missing_text=0)
    # 160 steps over the same 8 windows with a 4-step learning-rate cycle: the very
    # program the other tests compile (their cycle is 4 steps too), found in the cache.
    # Four "epochs" of 40 steps, not forty of 4: an epoch end writes a checkpoint.
    c = tiny_config(data, **{"train.epochs": 4, "train.steps_per_epoch": 40,
                             "train.restart_epochs": 0.1, "train.log_every": 4,
                             "train.ckpt_every": 10_000, "eval.val_every": 0})
    summary = train_and_evaluate(c, tmp_path / "w")
    assert summary["steps"] == 160 and summary["samples_per_s"] > 0
    loss = [r["loss"] for r in rows(tmp_path / "w", "train")]
    assert len(loss) == 40
    # (The stage-2 loss is an NLL and may go below zero: that counts as a 10x drop too.)
    assert np.mean(loss[-5:]) < loss[0] / 10, (loss[0], loss[-5:])


def test_same_seed_same_metrics(tmp_path, tiny_trained, compile_cache):
    from cotdrive_jax.train import train_and_evaluate

    # Run a is the session's tiny_trained (the same config, trained earlier in this process).
    data, run_a = tiny_trained
    c = tiny_config(data, **{"train.epochs": 1})
    a = json.loads((run_a / "summary.json").read_text())
    b = train_and_evaluate(c, tmp_path / "b")
    assert rows(run_a) == rows(tmp_path / "b")
    assert a["val"] == b["val"] and a["val"]["num_windows"] == COUNTS["val"]
    c2 = tiny_config(data, **{"train.epochs": 1, "seed": 1})
    other = train_and_evaluate(c2, tmp_path / "c")
    assert other["val"]["loss"] != a["val"]["loss"]
    cfg = json.loads((run_a / "config.json").read_text())
    assert cfg["model"]["text_dim"] == TEXT_DIM and cfg["model"]["fut_steps"] == 10
    tags = event_tags(run_a / "tb")
    assert {"train/loss", "train/lr", "val/rmse_avg", "val/loss"} <= tags


def event_tags(logdir: Path) -> set[str]:
    """Scalar tags of TensorBoard event files (TFRecord framing of Event protos)."""
    import struct

    from tensorboardX.proto import event_pb2

    tags = set()
    for path in logdir.glob("events.out.tfevents.*"):
        data = path.read_bytes()
        pos = 0
        while pos + 12 <= len(data):
            (n,) = struct.unpack("<Q", data[pos: pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12: pos + 12 + n])
            tags.update(v.tag for v in event.summary.value)
            pos += 12 + n + 4
    return tags


def test_nan_stops_and_keeps_last_good_checkpoint(tmp_path, train_data, compile_cache,
                                                  monkeypatch):
    from cotdrive_jax import train
    from cotdrive_jax.training.checkpoints import RunCheckpoints

    real = train.forecast_inputs.batch_fields
    calls = {"n": 0}

    def poisoned(batch):  # the 6th training batch (8 rows; val batches have 16) gets NaN
        out = real(batch)
        calls["n"] += len(out["lat"]) == 8
        if calls["n"] == 6 and len(out["lat"]) == 8:
            out = dict(out, fut=np.full_like(out["fut"], np.nan))
        return out

    monkeypatch.setattr(train.forecast_inputs, "batch_fields", poisoned)
    c = tiny_config(train_data, **{"train.ckpt_every": 4})
    with pytest.raises(train.NonFiniteLoss, match="at step 6 .*step 4"):
        train.train_and_evaluate(c, tmp_path / "w")
    ck = RunCheckpoints(tmp_path / "w")
    assert ck.latest.all_steps() == [4]
    ck.close()
    assert rows(tmp_path / "w", "error")[0]["step"] == 6
    # Resuming without the poison continues from the good step 4.
    monkeypatch.setattr(train.forecast_inputs, "batch_fields", real)
    summary = train.train_and_evaluate(c, tmp_path / "w")
    assert summary["steps"] == 8 and np.isfinite(summary["val"]["loss"])


# ---------------------------------------------------------------------- kill and resume
CHILD = textwrap.dedent("""
    import sys, time
    from cotdrive_jax import train
    stop = int(sys.argv[1])
    write = train.MetricsLog.write
    def slow_write(self, row):
        write(self, row)
        if row.get("step") == stop and row.get("split") == "train":
            print("REACHED", stop, flush=True)
            time.sleep(600)
    train.MetricsLog.write = slow_write
    train.main(["train"] + sys.argv[2:])
""")


def test_kill_mid_epoch_and_resume_equals_uninterrupted(tmp_path, train_data, compile_cache):
    from cotdrive_jax.train import train_and_evaluate

    overrides = {"train.epochs": 2, "train.ckpt_every": 2, "train.log_every": 1}
    flags = [f"--config={CONFIG}:tiny", f"--config.data.windows={train_data / 'windows'}",
             f"--config.data.text={train_data / 'text'}"] + [
        f"--config.{k}={v}" for k, v in overrides.items()]
    work = tmp_path / "killed"
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    env = child_env(compile_cache)
    # 4 steps per epoch: killed in step 7 (epoch 2; the newest checkpoint is step 6), so
    # the resumed run drops step 7's row and runs steps 7 and 8 again.
    proc = subprocess.Popen([sys.executable, str(script), "7", *flags, f"--workdir={work}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env, cwd=REPO)
    deadline = time.time() + 240
    out = []
    for line in proc.stdout:
        out.append(line)
        if line.startswith("REACHED") or time.time() > deadline:
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert any(x.startswith("REACHED") for x in out), "".join(out[-30:])
    assert max(r["step"] for r in rows(work)) == 7
    resumed = subprocess.run([sys.executable, "-m", "cotdrive_jax.train", *flags,
                              f"--workdir={work}"], capture_output=True, text=True,
                             env=env, cwd=REPO, timeout=300)
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    assert "resumed" in resumed.stderr and "at step 6" in resumed.stderr

    ref = train_and_evaluate(tiny_config(train_data, **overrides), tmp_path / "ref")
    killed = json.loads((work / "summary.json").read_text())
    assert rows(work) == rows(tmp_path / "ref")
    assert killed["val"] == ref["val"] and killed["best_step"] == ref["best_step"]
