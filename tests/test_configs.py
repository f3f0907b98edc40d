"""Config files: every dataset loads with and without :tiny, args parse, sweeps list."""

from __future__ import annotations

import pytest

from tests.test_train import REPO

NAMES = ("highd", "ngsim", "apolloscape", "sumo_highway", "sumo_urban")


@pytest.mark.parametrize("name", NAMES)
def test_config_loads(name):
    from cotdrive_jax.train import load_config, load_config_module

    c = load_config(REPO / "configs" / f"{name}.py")
    t = load_config(f"{REPO / 'configs' / name}.py:tiny")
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
    load_config_module(REPO / "configs" / f"{name}.py").sweep(lambda **kw: runs.append(kw))
    assert [r["model.ensemble"] for r in runs[:6]] == ["0", "1", "2", "3", "3x2", "3x3"]
    assert {"model.use_language": False} in runs and {"model.decoder": "mlp"} in runs


def test_sumo_highway_paper_variant_is_the_paper_setting():
    from cotdrive_jax.train import load_config

    c = load_config(f"{REPO}/configs/sumo_highway.py:paper")
    assert (c.train.epochs, c.model.hidden, c.model.ensemble) == (16, 64, "3x2")
    assert load_config(f"{REPO}/configs/sumo_highway.py:tiny,ensemble=3x3").model.ensemble \
        == "3x3"
    # The main job's sizing is a default: args given after the colon win over it.
    c = load_config(f"{REPO}/configs/sumo_highway.py:ensemble=3x3,epochs=9")
    assert (c.model.ensemble, c.train.epochs, c.model.hidden) == ("3x3", 9, 32)


def test_parse_arg():
    from cotdrive_jax import config_common as common
    from cotdrive_jax.train import load_config_module
    a = common.parse_arg("tiny,ensemble=3x3,epochs=2", **common.ARG_DEFAULTS)
    assert (a.tiny, a.ensemble, a.epochs, a.bf16) == (True, "3x3", 2, False)
    with pytest.raises(ValueError, match="unknown"):
        common.parse_arg("tinny", **common.ARG_DEFAULTS)
    with pytest.raises(ValueError, match="expected int"):
        common.parse_arg("epochs=two", **common.ARG_DEFAULTS)
    assert common.parse_arg("x=1.5,y", lazy=True).to_dict() == {"x": 1.5, "y": True}
    c = load_config_module(REPO / "configs" / "highd.py").get_config("bf16,epochs=3")
    assert c.model.dtype == "bfloat16" and c.train.epochs == 3
    with pytest.raises(ValueError, match="ensemble"):
        load_config_module(REPO / "configs" / "highd.py").get_config("ensemble=7")


def test_config_flags_command_line():
    from absl import flags
    from ml_collections import config_flags

    argv = ["prog", f"--config={REPO}/configs/highd.py:tiny", "--config.train.epochs=5",
            "--config.model.ensemble=3x3", "--config.language.source=student"]
    fv = flags.FlagValues()
    config_flags.DEFINE_config_file("config", None, "", flag_values=fv, sys_argv=argv)
    fv(argv)
    assert fv.config.train.epochs == 5 and fv.config.model.ensemble == "3x3"
    assert fv.config.model.hidden == 16 and fv.config.language.source == "student"


def test_missing_data_folder_message(tmp_path):
    from cotdrive_jax.train import data_folders, load_config

    c = load_config(f"{REPO}/configs/highd.py")
    c.data.windows = str(tmp_path / "missing")
    with pytest.raises(FileNotFoundError) as e:
        data_folders(c)
    assert "missing" in str(e.value) and "cotdrive_jax.data.prepare --source highd" in str(e.value)
