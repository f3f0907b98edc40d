"""Entry points log at INFO without JAX's backend-probe and orbax's per-save chatter."""

from __future__ import annotations

import subprocess
import sys


def test_no_backend_probe_noise_but_warnings_stay():
    code = ("import logging; from cotdrive_jax import cli_logging; cli_logging.setup(); "
            "import jax; jax.devices(); logging.getLogger('absl').info('orbax chatter'); "
            "logging.getLogger('absl').warning('a real warning'); "
            "logging.getLogger('cotdrive_jax.x').info('our own line')")
    err = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120).stderr
    assert "Unable to initialize backend" not in err and "orbax chatter" not in err
    assert "a real warning" in err and "our own line" in err
