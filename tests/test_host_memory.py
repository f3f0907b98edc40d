"""host_memory.keep_freed_memory: freed large blocks are reused instead of page-faulted in
again (what made every forecaster train step fault its ~230 MB of XLA temporaries in)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from cotdrive_jax import host_memory

# A child process allocates, touches and frees a 96 MiB block (over glibc's mmap
# threshold) once, then four more times, and prints the minor page faults of those four:
# without the setting each cycle faults the block in again, with it none does. (Faults,
# not pages: numpy asks for huge pages on large blocks, so one fault may map 2 MiB.)
CHILD = """
import resource, sys
import numpy as np
from cotdrive_jax import host_memory
if sys.argv[1] == "keep":
    assert host_memory.keep_freed_memory()
np.ones(96 << 20, np.uint8)
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(4):
    a = np.ones(96 << 20, np.uint8)  # touched: every page faulted in once
    del a
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""


def _faults(mode: str) -> int:
    env = {**os.environ, "COTDRIVE_MALLOC_REUSE": "1"}
    out = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True,
                         text=True, env=env, check=True)
    return int(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not host_memory._is_glibc(), reason="glibc's mallopt only")
def test_freed_blocks_are_reused_not_faulted_in_again():
    default, kept = _faults("default"), _faults("keep")
    assert default >= 4 * 48, default  # each cycle faulted the block in (>= 1 per 2 MiB)
    assert kept <= default / 20, (kept, default)  # no cycle did


def test_switched_off_by_the_environment_and_idempotent(monkeypatch):
    monkeypatch.setattr(host_memory, "_done", [])
    monkeypatch.setenv("COTDRIVE_MALLOC_REUSE", "0")
    assert host_memory.keep_freed_memory() is False
    monkeypatch.setenv("COTDRIVE_MALLOC_REUSE", "1")
    assert host_memory.keep_freed_memory() is False  # decided once per process
