"""Config files and the one override grammar: every dataset loads with and without :tiny,
by path and by name; args parse; overrides are typed by the field, and an unknown key
names the nearest one; sweeps list; reader/teacher --option values are typed."""

from __future__ import annotations

from pathlib import Path

import pytest

from cotdrive_jax import config_loader as loader

REPO = Path(__file__).resolve().parents[1]
NAMES = ("highd", "ngsim", "apolloscape", "sumo_highway", "sumo_urban")


@pytest.mark.parametrize("name", NAMES)
def test_config_loads(name):
    c = loader.load_config(REPO / "configs" / f"{name}.py")
    t = loader.load_config(f"{REPO / 'configs' / name}.py:tiny")
    assert c.name == name and c.language.source == "teacher"
    assert c.data.windows == f"runs/{name}/windows" and c.data.text.startswith(f"runs/{name}/")
    assert "python -m cotdrive_jax" in c.data.prepare
    assert t.model.hidden < c.model.hidden and t.train.epochs <= c.train.epochs
    assert c.train.lr == 1e-3 and c.train.lr_min == 1e-5 and c.train.alpha == 0.5
    assert c.train.batch_size == 64 and c.train.clip_norm > 0
    if name != "sumo_highway":  # the main job's default is sized for a 2-core CPU
        assert c.train.epochs == 16 and c.model.ensemble == "3x2" and c.model.hidden == 64
    assert c.eval.best_metric == ("wsade" if "urban" in name or name == "apolloscape"
                                  else "rmse_avg")
    runs = []
    loader.load_config_module(REPO / "configs" / f"{name}.py").sweep(
        lambda **kw: runs.append(kw))
    assert [r["model.ensemble"] for r in runs[:6]] == ["0", "1", "2", "3", "3x2", "3x3"]
    assert {"model.use_language": False} in runs and {"model.decoder": "mlp"} in runs
    # By name: the packaged file (the repo's configs/ is that folder).
    assert loader.load_config(f"{name}:tiny").to_dict() == t.to_dict()


def test_train_and_finetune_load_config_are_the_loader():
    from cotdrive_jax import train
    from cotdrive_jax.lm import finetune

    assert train.load_config("highd:tiny") == loader.load_config("configs/highd.py:tiny")
    assert finetune.load_config("student_smollm2:tiny").train.batch_size == 4


def test_configs_resolve_by_name_and_from_another_directory(tmp_path, monkeypatch):
    assert (REPO / "configs").resolve() == loader.configs_dir().resolve()
    assert set(NAMES) | {"student_smollm2"} == set(loader.config_names())
    monkeypatch.chdir(tmp_path)  # no configs/ here: configs/x.py is the packaged x
    assert loader.resolve_config("configs/highd.py") == loader.configs_dir() / "highd.py"
    assert loader.resolve_config("highd.py") == loader.configs_dir() / "highd.py"
    assert loader.load_config("configs/highd.py:tiny").model.hidden == 16
    own = tmp_path / "configs" / "highd.py"  # a file on disk wins over the packaged one
    own.parent.mkdir()
    own.write_text("import ml_collections\n\ndef get_config(arg=None):\n"
                   "    return ml_collections.ConfigDict({'arg': arg})\n")
    assert loader.load_config("configs/highd.py:x").arg == "x"
    with pytest.raises(FileNotFoundError, match="did you mean 'highd'"):
        loader.load_config("hihgd:tiny")
    with pytest.raises(FileNotFoundError, match="packaged: apolloscape, highd"):
        loader.load_config("elsewhere/highd.py")  # another folder: no fallback
    bad = tmp_path / "noconfig.py"
    bad.write_text("x = 1\n")
    with pytest.raises(ValueError, match="noconfig.py: a config file must define get_config"):
        loader.load_config(bad)
    assert loader.absolute_spec("highd:tiny") == "highd:tiny"
    assert loader.absolute_spec("configs/highd.py:x") == f"{own.resolve()}:x"


def test_sumo_highway_paper_variant_is_the_paper_setting():
    c = loader.load_config("sumo_highway:paper")
    assert (c.train.epochs, c.model.hidden, c.model.ensemble) == (16, 64, "3x2")
    assert loader.load_config("sumo_highway:tiny,ensemble=3x3").model.ensemble == "3x3"
    # The main job's sizing is a default: args given after the colon win over it.
    c = loader.load_config(f"{REPO}/configs/sumo_highway.py:ensemble=3x3,epochs=9")
    assert (c.model.ensemble, c.train.epochs, c.model.hidden) == ("3x3", 9, 32)


def test_parse_arg():
    from cotdrive_jax.configs import common

    a = loader.parse_arg("tiny,ensemble=3x3,epochs=2", **common.ARG_DEFAULTS)
    assert (a.tiny, a.ensemble, a.epochs, a.bf16) == (True, "3x3", 2, False)
    a = loader.parse_arg("tiny=false,bf16=yes,ensemble=3", **common.ARG_DEFAULTS)
    assert (a.tiny, a.bf16, a.ensemble) == (False, True, "3")  # typed by the defaults
    with pytest.raises(ValueError, match="'tinny' unknown; did you mean 'tiny'"):
        loader.parse_arg("tinny", **common.ARG_DEFAULTS)
    with pytest.raises(ValueError, match="epochs takes a value of type int, not 'two'"):
        loader.parse_arg("epochs=two", **common.ARG_DEFAULTS)
    with pytest.raises(ValueError, match="needs a value"):
        loader.parse_arg("epochs", **common.ARG_DEFAULTS)
    assert loader.parse_arg("x=1.5,y,z=false", lazy=True).to_dict() == {
        "x": 1.5, "y": True, "z": False}
    c = loader.load_config("highd:bf16,epochs=3")
    assert c.model.dtype == "bfloat16" and c.train.epochs == 3
    with pytest.raises(ValueError, match="ensemble"):
        loader.load_config("highd:ensemble=7")


def test_overrides_are_typed_by_the_field():
    c = loader.load_config("highd:tiny", [
        "train.epochs=5", "model.use_language=false", "train.progress=TRUE", "train.lr=1e-2",
        "model.ensemble=3", "language.source=none", "eval.top_k=0", "name=x y"])
    assert (c.train.epochs, c.model.use_language, c.train.progress) == (5, False, True)
    assert c.train.lr == 0.01 and isinstance(c.train.lr, float)
    # A str field keeps the text: "3" stays "3", "none" stays "none".
    assert (c.model.ensemble, c.language.source, c.name) == ("3", "none", "x y")
    for words, want in (("yes", True), ("off", False), ("1", True), ("False", False)):
        loader.apply_override(c, f"model.use_language={words}")
        assert c.model.use_language is want
    loader.apply_override(c, "train.restart_epochs=2")  # an int for a float field
    assert c.train.restart_epochs == 2.0 and isinstance(c.train.restart_epochs, float)
    s = loader.load_config("student_smollm2:tiny", [
        "data.limit=4", "data.buckets=(256, 512)", "data.val_limit=none", "model=/a/b"])
    assert (s.data.limit, s.data.buckets, s.data.val_limit, s.model) == (
        4, (256, 512), None, "/a/b")
    loader.apply_override(s, "data.buckets=[128,256]")  # a list literal for a tuple field
    assert s.data.buckets == (128, 256)


@pytest.mark.parametrize("item, match", [
    ("train.epoch=3", "no field 'train.epoch'; did you mean 'train.epochs'"),
    ("epochs=3", "no field 'epochs'; did you mean 'train.epochs'"),
    ("trian.lr=1", "did you mean 'train.lr'"),
    ("train.zzzzzz=1", "the fields of train: alpha, b1, b2, batch_size"),
    ("train.epochs.x=1", "train.epochs is a value, not a group"),
    ("train=3", "train is a group of fields"),
    ("train.epochs", "expected KEY=VALUE"),
    ("=3", "expected KEY=VALUE"),
    ("train.epochs=two", "train.epochs takes a value of type int, not 'two'"),
    ("train.epochs=1.5", "type int"),
    ("train.lr=fast", "type float"),
    ("model.use_language=maybe", "type bool"),
    ("data.windows=", None),  # an empty str is a str
])
def test_override_errors_name_the_key(item, match):
    c = loader.load_config("highd:tiny")
    if match is None:
        loader.apply_override(c, item)
        return
    with pytest.raises(ValueError, match=match) as e:
        loader.apply_override(c, item)
    assert str(e.value).startswith(f"--set {item!r}") or match == "expected KEY=VALUE"


def test_locked_config_and_placeholder_types():
    s = loader.load_config("student_smollm2")
    s.lock()
    loader.apply_override(s, "data.limit=8")
    with pytest.raises(ValueError, match="takes a value of type int"):
        loader.apply_override(s, "data.val_limit=true")
    with pytest.raises(ValueError, match="data.buckets takes a tuple"):
        loader.apply_override(s, "data.buckets=big")


def test_parse_value_and_options():
    pv = loader.parse_value
    assert [pv(x) for x in ("false", "True", "none", "null", "2", "2.5", "-3", "1e-3")] == [
        False, True, None, None, 2, 2.5, -3, 1e-3]
    assert pv("(1, 2)") == (1, 2) and pv("[1,2]") == [1, 2] and pv("'x'") == "x"
    assert pv('{"a": true, "b": null}') == {"a": True, "b": None}  # JSON
    for text in ("front", "@body.json", "http://127.0.0.1:8080/v1", "gpt-4-turbo", "1+2j",
                 "3x3", ""):
        assert pv(text) == text  # the text itself
    assert loader.parse_options(["check_rate=false", "frame_rate=2.5", "map=False",
                                 "reference=front"]) == {
        "check_rate": False, "frame_rate": 2.5, "map": False, "reference": "front"}
    with pytest.raises(ValueError, match="--option 'x': expected KEY=VALUE"):
        loader.parse_options(["x"])


def test_dotted_flags_are_overrides():
    argv = ["--config=highd:tiny", "--config.train.epochs=5", "--config.model.ensemble",
            "3x3", "--workdir", "w", "--set", "seed=2"]
    assert loader.dotted_flags(argv) == [
        "--config=highd:tiny", "--set", "train.epochs=5", "--set", "model.ensemble=3x3",
        "--workdir", "w", "--set", "seed=2"]
    assert loader.dotted_flags(["--student-config.model=/m"], "--student-config",
                               "--student-set") == ["--student-set", "model=/m"]


def test_train_cli_rejects_an_unknown_key_before_training(tmp_path, capsys):
    from cotdrive_jax import train

    with pytest.raises(SystemExit) as e:
        train.main(["train", "--config", "highd:tiny", "--config.train.epoch=1",
                    "--workdir", str(tmp_path / "w")])
    assert e.value.code == 2
    assert "did you mean 'train.epochs'" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


def test_prepare_option_false_is_false(tmp_path, monkeypatch):
    """`prepare --option check_rate=false` reached the reader as the truthy "false"."""
    from cotdrive_jax.data import prepare as prepare_mod

    seen = {}

    def fake_prepare(**kw):
        seen.update(kw["reader_options"])
        return {}

    monkeypatch.setattr(prepare_mod, "prepare", fake_prepare)
    monkeypatch.setattr(prepare_mod, "summary", lambda meta, out: None)
    prepare_mod.main(["--source", "apolloscape", "--path", str(tmp_path), "--out",
                      str(tmp_path / "o"), "--option", "check_rate=false", "--option",
                      "frame_rate=2.5", "--option", "sort_rows=True", "--dt", "0.1"])
    assert seen == {"check_rate": False, "frame_rate": 2.5, "sort_rows": True, "dt": 0.1}
    with pytest.raises(SystemExit):
        prepare_mod.main(["--source", "ngsim", "--path", ".", "--out", "o", "--option", "x"])


def test_missing_data_folder_message(tmp_path):
    from cotdrive_jax.train import data_folders

    c = loader.load_config(f"{REPO}/configs/highd.py")
    c.data.windows = str(tmp_path / "missing")
    with pytest.raises(FileNotFoundError) as e:
        data_folders(c)
    assert "missing" in str(e.value) and "cotdrive_jax.data.prepare --source highd" in str(e.value)
