"""bench/device/run.sh, the GPU benchmark: its --cpu-smoke run (the same stages on CPU at
tiny sizes) writes every section with numbers, and without a GPU it stops in one line."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "device" / "run.sh"
sys.path.insert(0, str(ROOT / "bench" / "device"))
import device_bench  # noqa: E402


def _env(tmp_path, **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("COTDRIVE_DEVICE_")}
    return {**env, "PYTHON": sys.executable, "TMPDIR": str(tmp_path), **extra}


def _number(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


def test_cpu_smoke_writes_every_section(tmp_path):
    try:
        device_bench.minilm_folder()
    except SystemExit as e:
        pytest.skip(str(e))
    out = tmp_path / "device.json"
    r = subprocess.run(["bash", str(SCRIPT), "--cpu-smoke", "--no-install"], cwd=ROOT,
                       env=_env(tmp_path, COTDRIVE_DEVICE_OUT=str(out)), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    d = json.loads(out.read_text())
    assert d["mode"] == "cpu-smoke" and d["device"]["platform"] == "cpu"
    for stage in device_bench.STAGES:
        assert d["stages"][stage]["status"] == "ok", d["stages"]
        assert _number(d["stages"][stage]["seconds"])
    f = d["forecaster"]["float32"]
    assert all(_number(f[k]) for k in ("train_samples_s", "infer_s", "compile_train_s"))
    assert math.isfinite(f["first_loss"])
    assert _number(d["text_encoder"]["float32"]["texts_s"])
    s = d["student"]
    assert _number(s["float32"]["annotations_s"]) and _number(s["float32"]["prefill_s"])
    assert s["float32"]["new_tokens"] == s["annotations"] * s["new_tokens_per_annotation"]
    names = " ".join(row["name"] for row in d["rows"])
    for part in ("forecaster train", "forecaster inference", "text encoder", "student"):
        assert part in names
    assert all(_number(row["value"]) and row["target"] is None for row in d["rows"])
    assert "GPU target" in r.stdout and f"wrote {out}" in r.stdout


def test_without_a_gpu_it_stops_in_one_line(tmp_path):
    out = tmp_path / "device.json"
    r = subprocess.run(["bash", str(SCRIPT), "--out", str(out)], cwd=ROOT,
                       env=_env(tmp_path, NVIDIA_SMI="false"), capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 3 and r.stdout == ""
    assert r.stderr.strip().count("\n") == 0 and "no NVIDIA GPU visible" in r.stderr
    assert not out.exists()
    # nvidia-smi names a GPU, JAX sees none (here: a CPU-only jaxlib): the first stage says so
    smi = tmp_path / "nvidia-smi"
    smi.write_text("#!/bin/sh\necho 'NVIDIA Test GPU'\n")
    smi.chmod(0o755)
    env = _env(tmp_path, NVIDIA_SMI=str(smi), JAX_PLATFORMS="cpu")
    r = subprocess.run(["bash", str(SCRIPT), "--out", str(out), "--no-install"], cwd=ROOT,
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, (r.stdout[-2000:], r.stderr[-2000:])
    assert "no GPU visible to JAX" in r.stderr.strip().splitlines()[-1]
    assert json.loads(out.read_text())["gpu"] == "NVIDIA Test GPU"
