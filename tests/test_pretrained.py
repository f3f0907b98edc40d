"""Pretrained folders (cotdrive_jax/pretrained.py, model/pretrained.py): a training workdir
-> config.json + model.safetensors + README.md; Forecaster.from_pretrained gives exactly
the saved model; a missing, extra or misshapen tensor is one line naming it; evaluate and
export take the folder with the workdir gone; the PyTorch twin loads it at the export's
parity tolerance.

One module fixture: a `:tiny` workdir (config.json + a best/ checkpoint of initial
parameters, as cotdrive_jax.train leaves it, without training) on small generated windows,
scored by evaluate --workdir, saved as a pretrained folder, then moved away.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import nnx
from safetensors.numpy import load_file, save_file

from tests.window_fixtures import small_task, write_prepared

REPO = Path(__file__).resolve().parents[1]
TEXT_DIM = 8
COUNTS = {"train": 16, "val": 8, "test": 12}
SLUG = "fake-encoder-max"


def make_data(root: Path) -> Path:
    """Prepared windows (root/windows) and random text features (root/text), the last two
    rows of each split unannotated."""
    write_prepared(root / "windows", small_task("highway", hist_steps=6, fut_steps=10), COUNTS)
    feats = root / "text" / "features" / SLUG
    feats.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for split, n in COUNTS.items():
        np.save(feats / f"{split}.npy", rng.normal(size=(n - 2, TEXT_DIM)).astype(np.float32))
    (feats / "features.json").write_text(json.dumps({"model_id": "fake/encoder",
                                                     "pool": "max", "hidden": TEXT_DIM}))
    return root


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """(data root, pretrained folder, evaluate --workdir's report, where the workdir went)."""
    from cotdrive_jax import evaluate, pretrained, train
    from cotdrive_jax.data import forecast_inputs
    from cotdrive_jax.training.checkpoints import RunCheckpoints

    root = tmp_path_factory.mktemp("pretrained")
    data = make_data(root / "data")
    c = train.load_config(f"{REPO / 'configs' / 'sumo_highway.py'}:tiny")
    c.data.windows, c.data.text = str(data / "windows"), str(data / "text")
    c = train.resolve_config(c, forecast_inputs.task_of(data / "windows"), TEXT_DIM)
    work = root / "work"
    work.mkdir()
    train.save_config(c, work)
    _, params, rest = train.abstract_model(c.model)
    rng = np.random.default_rng(3)  # random parameters, no initialiser compiled
    params = jax.tree.map(lambda a: jax.numpy.asarray(
        rng.uniform(-1, 1, a.shape) / np.sqrt(a.shape[-2] if len(a.shape) > 1 else 4),
        a.dtype), params)
    ckpts = RunCheckpoints(work)
    ckpts.save_best(7, {"params": params, "rest": rest}, {"step": 7, "val": {"rmse_avg": 1.5}})
    ckpts.close()
    report = evaluate.evaluate(work, figures=0, print_table=False)
    out = root / "hub" / "tiny-highway"
    pretrained.main(["--workdir", str(work), "--out", str(out)])
    gone = root / "work_moved"
    shutil.move(work, gone)  # nothing below may read the workdir
    return data, out, report, gone


FAST = {"xla_backend_optimization_level": 0}  # compiles several times faster


def window_batch(data: Path) -> dict:
    from cotdrive_jax.data import forecast_inputs

    arrays = forecast_inputs.forecast_arrays(data / "windows", data / "text", "test")
    return forecast_inputs.batch_fields({k: np.asarray(v) for k, v in arrays.items()})


@pytest.fixture(scope="module")
def loaded(folder):
    """(Forecaster.from_pretrained(folder), its jitted forward(state, batch), its outputs
    on the test windows)."""
    from cotdrive_jax.model import Forecaster

    model = Forecaster.from_pretrained(folder[1])
    graphdef, state = nnx.split(model)
    batch = window_batch(folder[0])
    fn = jax.jit(lambda s, b: nnx.merge(graphdef, s)(b)).lower(state, batch).compile(FAST)
    return model, fn, jax.device_get(fn(state, batch))


def test_layout_config_and_card(folder):
    data, out, report, gone = folder
    assert {p.name for p in out.iterdir()} >= {"config.json", "model.safetensors", "README.md"}
    meta = json.loads((out / "config.json").read_text())
    assert meta["format"] == "cotdrive_jax.pretrained/1"
    assert meta["model"]["text_dim"] == TEXT_DIM and meta["model"]["dtype"] == "float32"
    assert meta["task"]["name"] == "highway" and meta["task"]["fut_steps"] == 10
    assert meta["text_encoder"] == {"slug": SLUG, "model_id": "fake/encoder", "pool": "max",
                                    "text_dim": TEXT_DIM, "source": "teacher",
                                    "use_language": True}
    assert meta["source"]["checkpoint"] == "best" and meta["source"]["step"] == 7
    assert meta["training"]["data"]["windows"] == str(data / "windows")
    tensors = load_file(str(out / "model.safetensors"))
    assert "language.lstm.wx.kernel" in tensors and "decoder.head.layers.1.kernel" in tensors
    assert all(t.dtype == np.float32 for t in tensors.values())
    assert meta["num_parameters"] == sum(t.size for t in tensors.values())
    card = (out / "README.md").read_text()
    assert report["table"] in card and report["min_k_table"] in card  # the test metrics
    assert "python -m cotdrive_jax.train --config configs/sumo_highway.py" in card
    assert str(data / "windows") in card and "`fake/encoder`" in card and "rmse_avg 1.500" in card
    assert '"hidden": 16' in card  # the config
    assert not gone.with_name("work").exists()


def test_round_trip_is_exact(folder, loaded, tmp_path):
    from cotdrive_jax import evaluate
    from cotdrive_jax.model import Forecaster

    data, out, _, gone = folder
    model, fn, want = loaded
    saved = load_file(str(out / "model.safetensors"))
    # The workdir's checkpoint, tensor for tensor (restore_model reads orbax's files).
    _, _, params, _, _ = evaluate.restore_model(gone)
    for path, var in nnx.to_flat_state(params):
        np.testing.assert_array_equal(np.asarray(var.get_value()),
                                      saved[".".join(map(str, path))])
    model.save_pretrained(tmp_path / "again")
    again = Forecaster.from_pretrained(tmp_path / "again")
    graphdef, state = nnx.split(again)
    assert graphdef == nnx.graphdef(model)  # the same module: one compiled forward runs both
    got = jax.device_get(fn(state, window_batch(data)))
    assert got.keys() == want.keys()
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert np.isfinite(want["traj"]).all() and want["traj"].std() > 0
    assert json.loads((tmp_path / "again" / "config.json").read_text())["model"] == \
        json.loads((out / "config.json").read_text())["model"]


def test_restore_fills_what_the_folder_does_not_say(folder, tmp_path):
    """A bare Forecaster.save_pretrained folder evaluates with the default train/eval
    settings; a folder whose training text folder is gone scores without annotations when
    evaluate asks for that (and names the folder otherwise)."""
    from cotdrive_jax import pretrained, train
    from cotdrive_jax.model import Forecaster

    data, out, _, _ = folder
    Forecaster.from_pretrained(out).save_pretrained(tmp_path / "bare")
    config, *_ = pretrained.restore(tmp_path / "bare", windows=str(data / "windows"),
                                    text=str(data / "text"))
    assert config.train.alpha == 0.5 and config.eval.batch_size == 256
    assert train.data_folders(config)["windows"] == str(data / "windows")
    moved = tmp_path / "moved"
    shutil.copytree(out, moved)
    meta = json.loads((moved / "config.json").read_text())
    meta["training"]["data"]["text"] = str(tmp_path / "gone")
    (moved / "config.json").write_text(json.dumps(meta))
    config, *_ = pretrained.restore(moved, score_without_text=True)
    assert config.language.source == "none" and train.data_folders(config)["text"] is None
    config, *_ = pretrained.restore(moved)
    with pytest.raises(FileNotFoundError, match="gone"):
        train.data_folders(config)
    config, *_ = pretrained.restore(moved, text=str(data / "text"))
    assert config.data.feature_slug == SLUG  # pinned to the training features


def _broken(out: Path, tmp_path: Path, edit) -> Path:
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    tensors = load_file(str(bad / "model.safetensors"))
    edit(tensors)
    save_file(tensors, str(bad / "model.safetensors"))
    return bad


@pytest.mark.parametrize("case,edit,message", [
    ("missing", lambda t: t.pop("decoder.head.layers.1.kernel"),
     "model.safetensors: tensor 'decoder.head.layers.1.kernel' is missing, the config "
     "expects shape (16, 5) float32"),
    ("extra", lambda t: t.update({"decoder.head.layers.2.kernel": np.zeros((5, 5), "f4")}),
     "model.safetensors: tensor 'decoder.head.layers.2.kernel' is not a variable of the "
     "model the config describes"),
    ("shape", lambda t: t.update({"decoder.head.layers.1.kernel": np.zeros((16, 3), "f4")}),
     "model.safetensors: tensor 'decoder.head.layers.1.kernel' has shape (16, 3), the "
     "config expects (16, 5)"),
    ("dtype", lambda t: t.update({"decoder.head.layers.1.kernel": np.zeros((16, 5), "f2")}),
     "model.safetensors: tensor 'decoder.head.layers.1.kernel' has dtype float16, the "
     "config expects float32"),
])
def test_bad_tensor_is_one_line_naming_it(folder, tmp_path, case, edit, message):
    from cotdrive_jax.model import Forecaster

    bad = _broken(folder[1], tmp_path, edit)
    with pytest.raises(ValueError) as e:
        Forecaster.from_pretrained(bad)
    assert str(e.value) == message, case


def test_not_a_pretrained_folder(folder, tmp_path):
    from cotdrive_jax import pretrained
    from cotdrive_jax.model import Forecaster

    _, out, _, gone = folder
    with pytest.raises(ValueError, match="a training workdir"):
        Forecaster.from_pretrained(gone)
    with pytest.raises(FileNotFoundError, match="not a pretrained forecaster folder"):
        Forecaster.from_pretrained(tmp_path)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    with pytest.raises(SystemExit):  # never replaces a folder of someone else's files
        pretrained.main(["--workdir", str(gone), "--out", str(mine)])
    assert (mine / "notes.txt").read_text() == "keep"


def test_evaluate_pretrained_equals_evaluate_workdir(folder, tmp_path, capsys):
    from cotdrive_jax import evaluate

    data, out, want, _ = folder
    evaluate.main(["--pretrained", str(out), "--windows", str(data / "windows"),
                   "--text", str(data / "text"), "--out", str(tmp_path / "eval"),
                   "--figures", "0"])
    assert "checkpoint pretrained (step 7)" in capsys.readouterr().out
    got = json.loads((tmp_path / "eval" / "test.json").read_text())
    assert got["model"] == want["model"] and got["constant_velocity"] == want["constant_velocity"]
    assert got["table"] == want["table"] and got["loss"] == pytest.approx(want["loss"])
    assert got["workdir"] is None and got["pretrained"] == str(out.resolve())
    # Windows of another task are refused, naming the field.
    other = write_prepared(tmp_path / "w5", small_task("highway", hist_steps=6, fut_steps=5))
    with pytest.raises(SystemExit):
        evaluate.main(["--pretrained", str(out), "--windows", str(other)])
    assert "fut_steps=5, the model was trained on fut_steps=10" in capsys.readouterr().err


def test_export_pretrained(folder, tmp_path, capsys):
    from cotdrive_jax.export.__main__ import main

    _, out, _, _ = folder
    main(["--pretrained", str(out), "--out", str(tmp_path / "torch")])
    assert "pretrained checkpoint, step 7" in capsys.readouterr().out
    meta = json.loads((tmp_path / "torch" / "config.json").read_text())
    assert meta["source"]["pretrained"] == str(out.resolve())
    report = json.loads((tmp_path / "torch" / "verify.json").read_text())
    assert "12 windows of the test split" in report["windows"]
    assert all(r["excess"] <= 0 for r in report["outputs"].values())


def test_torch_loads_the_folder_at_export_parity(folder, loaded):
    torch = pytest.importorskip("torch")
    from cotdrive_jax.export.pretrained import load_pretrained
    from cotdrive_jax.export.workdir import ATOL, RTOL, compare, to_torch

    data, out, _, _ = folder
    want = loaded[2]
    module = load_pretrained(out)
    with torch.no_grad():
        got = module(to_torch(window_batch(data)))
    rows = compare(want, got)
    assert all(r["excess"] <= 0 for r in rows.values()), (ATOL, RTOL, rows)
