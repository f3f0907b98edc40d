"""The package installs: `pip install .` (not editable) into a fresh virtual environment,
then, from a folder outside the repository, `python -m cotdrive_jax.train --help` and a
`:tiny` config by name and by path (`configs/highd.py`, not on disk there: the packaged
config) trains on generated windows.

The venv sees the system's site-packages (jax, flax, ... are not downloaded again), and
pip installs our package alone (--no-deps, --no-build-isolation) from a copy of the
repository's packaging files and sources.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.window_fixtures import small_task, write_prepared

# ~1 min on 2 idle cores (the install 5 s, the rest the tiny run's compilation); the
# limit leaves room for a loaded machine.
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]
REPO = Path(__file__).resolve().parents[1]
# What a wheel is built from: the packaging files, the sources and the configs/ link.
COPIED = ("pyproject.toml", "README.md", "cotdrive_jax", "configs")


def _data(root: Path) -> Path:
    """Small highway windows in root/windows and random text features in root/text."""
    write_prepared(root / "windows", small_task("highway", hist_steps=6, fut_steps=10),
                   {"train": 16, "val": 8, "test": 8}, seed=0)
    feats = root / "text" / "features" / "fake-encoder-max"
    feats.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for split, n in (("train", 16), ("val", 8), ("test", 8)):
        np.save(feats / f"{split}.npy", rng.normal(size=(n, 8)).astype(np.float32))
    return root


@pytest.fixture(scope="module")
def venv(tmp_path_factory):
    """(python of a venv holding a non-editable install, a folder outside the repo)."""
    root = tmp_path_factory.mktemp("install")
    src = root / "src"
    src.mkdir()
    for name in COPIED:
        path = REPO / name
        if path.is_dir() and not path.is_symlink():
            shutil.copytree(path, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(path, src / name, follow_symlinks=False)
    # No pip of its own: the system's pip (visible through --system-site-packages)
    # installs into the venv it runs in.
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip",
                    str(root / "venv")], check=True, timeout=120)
    python = root / "venv" / "bin" / "python"
    proc = subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps",
                           "--no-build-isolation", "--no-index", str(src)],
                          capture_output=True, text=True, timeout=300, env=_env(),
                          cwd=root)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    shutil.rmtree(src)  # nothing of the source tree is left to import from
    elsewhere = root / "elsewhere"
    elsewhere.mkdir()
    return python, elsewhere


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.update(JAX_PLATFORMS="cpu", HF_HUB_OFFLINE="1", PIP_DISABLE_PIP_VERSION_CHECK="1")
    return env


def _run(venv, *args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    python, cwd = venv
    return subprocess.run([str(python), *args], capture_output=True, text=True, cwd=cwd,
                          env=_env(), timeout=timeout)


def test_installed_not_editable_with_its_configs(venv):
    python, _ = venv
    proc = _run(venv, "-c", "import json, cotdrive_jax, cotdrive_jax.config_loader as c; "
                "print(json.dumps([cotdrive_jax.__file__, str(c.configs_dir()), "
                "c.config_names()]))")
    assert proc.returncode == 0, proc.stderr[-3000:]
    module, configs, names = json.loads(proc.stdout)
    venv_root = python.parent.parent
    assert Path(module).is_relative_to(venv_root), module  # the venv's copy, not the repo
    assert Path(configs).is_relative_to(venv_root) and (Path(configs) / "highd.py").is_file()
    assert {"highd", "sumo_highway", "student_smollm2"} <= set(names)
    # the int8 kernel's source ships with the package (it is compiled on first use)
    proc = _run(venv, "-c", "from cotdrive_jax.lm import int8_kernel as k; "
                "print(k.SOURCE, k.SOURCE.is_file())")
    assert proc.returncode == 0 and proc.stdout.split()[-1] == "True", proc.stdout + proc.stderr
    assert Path(proc.stdout.split()[0]).is_relative_to(venv_root)


def test_train_help_and_a_tiny_config_from_outside_the_repo(venv):
    proc = _run(venv, "-m", "cotdrive_jax.train", "--help")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "--config" in proc.stdout and "--set" in proc.stdout and "highd" in proc.stdout
    # By path: configs/highd.py is not here, so it is the packaged one; a misspelt key
    # fails before training, naming the nearest key.
    proc = _run(venv, "-m", "cotdrive_jax.train", "--config", "configs/highd.py:tiny",
                "--set", "train.epoch=1", "--workdir", "never")
    assert proc.returncode == 2 and "did you mean 'train.epochs'" in proc.stderr, proc.stderr
    # By name, trained on generated windows (the flag syntax of ml_collections too).
    data = _data(venv[1] / "data")
    proc = _run(venv, "-m", "cotdrive_jax.train", "--config", "highd:tiny",
                "--set", f"data.windows={data / 'windows'}",
                f"--config.data.text={data / 'text'}", "--set", "train.epochs=1",
                "--set", "eval.figures=0", "--workdir", "run", timeout=1500)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads((venv[1] / "run" / "summary.json").read_text())
    assert summary["steps"] == 2 and np.isfinite(summary["val"]["loss"])
    assert json.loads((venv[1] / "run" / "config.json").read_text())["name"] == "highd"
