"""Data-parallel training on 4 fake CPU devices gives the 1-device losses.

One subprocess with XLA_FLAGS=--xla_force_host_platform_device_count=4 (set before jax
is imported) trains the same tiny run over a mesh of all 4 devices (config.train.devices)
through the real loop, steps issued back to back (docs/design.md 9.3: the loop waits for each
step, so no rendezvous hang); the 1-device reference runs in the test process. (2
devices in one process are the reference of tests/test_distributed.py.)
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np

from tests.train_fixtures import REPO, child_env, rows, tiny_config

OVERRIDES = {"train.epochs": 2, "train.log_every": 1, "eval.val_every": 0}

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    assert jax.device_count() == 4, jax.devices()
    from tests.train_fixtures import rows, tiny_config
    from cotdrive_jax.train import train_and_evaluate
    from pathlib import Path
    data, work, OVERRIDES = Path(sys.argv[1]), Path(sys.argv[2]), json.loads(sys.argv[3])
    out = {}
    for n in (4,):
        c = tiny_config(data, **{"train.devices": n, **OVERRIDES})
        s = train_and_evaluate(c, work / f"d{n}")
        out[n] = {"loss": [r["loss"] for r in rows(work / f"d{n}", "train")],
                  "traj_nll": [r["traj_nll"] for r in rows(work / f"d{n}", "train")],
                  "devices": s["devices"]}
    try:
        train_and_evaluate(tiny_config(data, **{"train.batch_size": 6}), work / "bad")
    except ValueError as e:
        out["error"] = str(e)
    print("RESULT", json.dumps(out))
""")


def test_four_devices_match_one(tmp_path, train_data, compile_cache):
    from cotdrive_jax.train import train_and_evaluate

    data = train_data
    # The 1-device reference runs here (its program is in the session's cache).
    ref = train_and_evaluate(tiny_config(data, **OVERRIDES, **{"train.devices": 1}),
                             tmp_path / "d1")
    one = {"loss": [r["loss"] for r in rows(tmp_path / "d1", "train")],
           "traj_nll": [r["traj_nll"] for r in rows(tmp_path / "d1", "train")],
           "devices": ref["devices"]}
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(data), str(tmp_path / "w"),
                           json.dumps(OVERRIDES)],
                          capture_output=True, text=True, env=child_env(compile_cache, 4),
                          cwd=REPO, timeout=420)
    lines = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = json.loads(lines[0][len("RESULT "):])
    assert one["devices"] == 1 and len(one["loss"]) == 8
    for n in ("4",):
        assert out[n]["devices"] == int(n)
        np.testing.assert_allclose(out[n]["loss"], one["loss"], rtol=2e-4, atol=2e-5)
        np.testing.assert_allclose(out[n]["traj_nll"], one["traj_nll"], rtol=2e-4, atol=2e-5)
    assert "not divisible by the 4 devices" in out["error"]
