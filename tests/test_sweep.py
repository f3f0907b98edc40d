"""launch/sweep.py: runs a config's sweep (two tiny runs here) and prints one table."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.train_fixtures import CONFIG, REPO, child_env

TWO_SEEDS = """
import importlib.util

_spec = importlib.util.spec_from_file_location("sweep_base", "{base}")
_base = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_base)


def get_config(arg=None):
    return _base.get_config(arg)


def sweep(add):
    add(seed=0)
    add(seed=1)
"""


def test_sweep_runs_two_tiny_runs(tmp_path, train_data, compile_cache):
    data = train_data
    listing = subprocess.run([sys.executable, "launch/sweep.py", "--config", f"{CONFIG}:tiny",
                              "--workdir", str(tmp_path / "sw"), "--list"],
                             capture_output=True, text=True, cwd=REPO, timeout=60)
    names = listing.stdout.split()
    assert names[:6] == [f"ensemble={e}" for e in ("0", "1", "2", "3", "3x2", "3x3")]
    assert "use_language=False" in names and "decoder=mlp" in names
    # Two runs that differ in the seed only: the compiled programs of the other tiny
    # runs serve both (a sweep over ensembles would compile new models).
    config = tmp_path / "two_seeds.py"
    config.write_text(TWO_SEEDS.format(base=CONFIG))
    cmd = [sys.executable, "launch/sweep.py", "--config", f"{config}:tiny", "--workdir",
           str(tmp_path / "sw"), "--procs", "2",
           "--set", f"data.windows={data / 'windows'}", "--set", f"data.text={data / 'text'}",
           "--set", "train.epochs=1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=420,
                          env=child_env(compile_cache))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    rows = [x for x in lines if x.startswith("| seed=")]
    assert [r.split("|")[1].strip() for r in rows] == ["seed=0", "seed=1"]
    assert any(x.startswith("| constant velocity") for x in lines)
    summary = json.loads((tmp_path / "sw" / "sweep.json").read_text())
    assert set(summary["results"]) == {"seed=0", "seed=1"}
    assert json.loads((tmp_path / "sw" / "seed=1" / "config.json").read_text())["seed"] == 1
    assert summary["results"]["seed=0"] != summary["results"]["seed=1"]
