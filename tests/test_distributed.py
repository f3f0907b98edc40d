"""Training across processes with jax.distributed: 2 CPU processes (gloo) on one machine
give the losses and validation metrics of one process with 2 devices.

The real command, `python -m cotdrive_jax.train --config configs/sumo_highway.py:tiny ...`,
runs as

  reference   1 process, XLA_FLAGS=--xla_force_host_platform_device_count=2: the same
              2-device data-parallel step, the global batch of 8 split 4 + 4;
  two         2 processes with 1 device each, found through a local coordinator
              (JAX_COORDINATOR_ADDRESS=127.0.0.1:<free port>, JAX_NUM_PROCESSES=2,
              JAX_PROCESS_ID=0/1: sharding.distributed_args); each process reads its
              own shard of the training windows (4 rows a step) and every process the
              whole val split. It runs in two legs: steps 1-4 (train.max_steps=4: the
              first epoch, a validation and a checkpoint from both processes), then the
              same command again without max_steps, which restores that checkpoint
              (orbax state + each process's grain iterator) and trains steps 5-8.

The reference runs beside the two legs (3 processes on 2 cores). Compiling dominates
the time, so every run compiles at XLA_FLAGS=--xla_backend_optimization_level=0 (half
the compile time of the default; the same flags on both sides, so the comparison is
unchanged) and shares a persistent compilation cache (the second leg's process 0 reads
its programs back). The processes drift apart while compiling; train.py compiles each
step program ahead and then waits at a barrier, which is what keeps gloo (30 s for a
late peer) from failing here.

Tolerance: the curves cannot be equal bit for bit. The striding pipeline gives process
k the global rows k, k+2, ... of a step, so the two devices sum the same 8 rows in other
groupings than the reference's contiguous halves (float addition is not associative);
the measured gap is at most ~2e-7 relative on the losses and ~1e-6 on the val metrics
(8 steps, float32), so rtol 1e-5 (atol 1e-6 for values near zero) leaves room for that
and still catches a real difference: other rows in a step (both processes reading the
same shard, say) move its loss by ~1e-2 (consecutive steps' losses differ by 0.03-0.15).

Every subprocess has a timeout; the whole test a deadline: on any failure every process
is killed and the message carries their stderr.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.train_fixtures import CONFIG, REPO, rows

DEADLINE_S = 420  # the whole test: ~160 CPU-s; 85-90 s on 2 idle cores, 3 min at load 5
RTOL, ATOL = 1e-5, 1e-6


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def env_for(cache: Path, devices: int, **extra: str) -> dict:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("JAX_", "SLURM_", "OMPI_", "COTDRIVE_DISTRIBUTED"))
           and k not in ("JOB_COMPLETION_INDEX", "XLA_FLAGS")}
    env.update(JAX_PLATFORMS="cpu", HF_HUB_OFFLINE="1", PYTHONPATH=str(REPO),
               XLA_FLAGS=f"--xla_force_host_platform_device_count={devices} "
                         "--xla_backend_optimization_level=0",
               JAX_COMPILATION_CACHE_DIR=str(cache),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0", **extra)
    return env


def train_cmd(data: Path, workdir: Path, *overrides: str) -> list[str]:
    return [sys.executable, "-m", "cotdrive_jax.train", f"--config={CONFIG}:tiny",
            f"--config.data.windows={data / 'windows'}", f"--config.data.text={data / 'text'}",
            "--config.train.log_every=1", f"--workdir={workdir}", *overrides]


class Procs:
    """Popen'd processes with their stderr in files; `wait` enforces one deadline."""

    def __init__(self, tmp: Path, deadline: float):
        self.tmp, self.deadline, self.procs = tmp, deadline, {}

    def start(self, name: str, cmd: list[str], env: dict) -> None:
        out = open(self.tmp / f"{name}.out", "w")  # noqa: SIM115 (closed in report)
        err = open(self.tmp / f"{name}.err", "w")  # noqa: SIM115
        self.procs[name] = (subprocess.Popen(cmd, cwd=REPO, env=env, stdout=out, stderr=err,
                                             stdin=subprocess.DEVNULL), out, err)

    def wait(self, *names: str) -> None:
        """Wait for all of `names`; the first non-zero exit (or the deadline) kills every
        process and fails with their logs (one process of several that fails leaves the
        others waiting in a collective)."""
        pending = list(names)
        while pending:
            for name in list(pending):
                code = self.procs[name][0].poll()
                if code is None:
                    continue
                if code != 0:
                    self.fail(f"{name} exited with {code}")
                pending.remove(name)
            if pending and time.monotonic() > self.deadline:
                self.fail(f"{', '.join(pending)} still running at the {DEADLINE_S} s deadline")
            time.sleep(0.2)

    def kill(self) -> None:
        for proc, out, err in self.procs.values():
            if proc.poll() is None:
                proc.kill()
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    pass
            out.close()
            err.close()

    def log(self, name: str, stream: str = "err") -> str:
        return (self.tmp / f"{name}.{stream}").read_text(errors="replace")

    def fail(self, why: str) -> None:
        self.kill()
        logs = "\n".join(f"--- {n} stderr (last 3000 chars) ---\n{self.log(n)[-3000:]}"
                         for n in self.procs)
        pytest.fail(f"{why}\n{logs}", pytrace=False)


def curve(workdir: Path, split: str) -> dict[int, dict]:
    out = {}
    for r in rows(workdir, split):
        assert r["step"] not in out, f"step {r['step']} logged twice in {workdir}"
        out[r["step"]] = r
    return out


def assert_rows_match(two: dict[int, dict], one: dict[int, dict], what: str) -> None:
    assert sorted(two) == sorted(one), (what, sorted(two), sorted(one))
    for step, ref in one.items():
        got = two[step]
        keys = {k for k, v in ref.items() if isinstance(v, float)}
        assert keys == {k for k, v in got.items() if isinstance(v, float)}, (what, step)
        for k in sorted(keys):
            np.testing.assert_allclose(got[k], ref[k], rtol=RTOL, atol=ATOL,
                                       err_msg=f"{what} step {step} {k}")


def test_two_processes_match_one(tmp_path, train_data, compile_cache):
    data = train_data
    procs = Procs(tmp_path, time.monotonic() + DEADLINE_S)
    t0 = time.monotonic()
    try:
        one, two = tmp_path / "one", tmp_path / "two"
        procs.start("one", train_cmd(data, one), env_for(compile_cache, 2))

        def leg(name: str, *overrides: str) -> None:
            port = free_port()
            for i in range(2):
                env = env_for(compile_cache, 1, JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                              JAX_COORDINATOR_BIND_ADDRESS=f"127.0.0.1:{port}",
                              JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(i),
                              COTDRIVE_DISTRIBUTED_TIMEOUT="120")
                procs.start(f"{name}.p{i}", train_cmd(data, two, *overrides), env)
            procs.wait(f"{name}.p0", f"{name}.p1")

        leg("leg1", "--config.train.max_steps=4")
        first = curve(two, "train")
        leg("leg2")
        procs.wait("one")
        wall = time.monotonic() - t0

        # The first leg stopped after the first epoch; the second restored it.
        assert sorted(first) == [1, 2, 3, 4]
        assert "resumed from" in procs.log("leg2.p0") and "at step 4" in procs.log("leg2.p0")
        ref_train, ref_val = curve(one, "train"), curve(one, "val")
        assert sorted(ref_train) == list(range(1, 9)) and sorted(ref_val) == [4, 8]
        assert_rows_match(curve(two, "train"), ref_train, "train")
        assert_rows_match(curve(two, "val"), ref_val, "val")

        s1 = json.loads((one / "summary.json").read_text())
        s2 = json.loads((two / "summary.json").read_text())
        assert (s1["processes"], s1["devices"], s2["processes"], s2["devices"]) == (1, 2, 2, 2)
        assert s2["steps"] == s1["steps"] == 8 and s2["best_step"] == s1["best_step"]
        np.testing.assert_allclose(s2["best"], s1["best"], rtol=RTOL)
        # Both processes wrote their iterator state into every checkpoint; process 0
        # alone logs and prints the summary line.
        for step in (4, 8):
            names = sorted(p.name for p in (two / "checkpoints" / str(step) / "data")
                           .glob("process_*.json"))
            assert names == ["process_0-of-2.json", "process_1-of-2.json"], (step, names)
        assert sorted(int(p.name) for p in (two / "best").iterdir() if p.name.isdigit()) \
            == [s1["best_step"]]
        assert "trained 8 steps" in procs.log("leg2.p0", "out")
        assert "trained" not in procs.log("leg2.p1", "out")  # (gloo prints a line there)
        assert "epoch 2 step 8: val loss" not in procs.log("leg2.p1")
        print(f"1 vs 2 processes: {wall:.0f} s wall; losses "
              f"{[round(ref_train[s]['loss'], 6) for s in sorted(ref_train)]}")
    finally:
        procs.kill()


# ------------------------------------------------------------- cluster environments
def test_distributed_args_from_the_environment():
    from cotdrive_jax.sharding import cluster_env, distributed_args

    assert distributed_args({}) is None
    jax_env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "4",
               "JAX_PROCESS_ID": "3"}
    assert distributed_args(jax_env) == {
        "coordinator_address": "10.0.0.1:1234", "num_processes": 4, "process_id": 3,
        "cluster_detection_method": "deactivate"}
    # Kubernetes Indexed Job / JobSet: the pod's index is the process id.
    k8s = {"JAX_COORDINATOR_ADDRESS": "train-workers-0-0.train:1234",
           "JAX_NUM_PROCESSES": "2", "JOB_COMPLETION_INDEX": "1",
           "COTDRIVE_DISTRIBUTED_TIMEOUT": "60"}
    assert distributed_args(k8s) == {
        "coordinator_address": "train-workers-0-0.train:1234", "num_processes": 2,
        "process_id": 1, "cluster_detection_method": "deactivate",
        "initialization_timeout": 60}
    # One process, or switched off: no coordinator.
    assert distributed_args({**jax_env, "JAX_NUM_PROCESSES": "1", "JAX_PROCESS_ID": "0"}) \
        is None
    assert distributed_args({**jax_env, "COTDRIVE_DISTRIBUTED": "0"}) is None
    for bad, match in (({"JAX_NUM_PROCESSES": ""}, "JAX_NUM_PROCESSES"),
                       ({"JAX_PROCESS_ID": "4"}, r"not in \[0, JAX_NUM_PROCESSES=4\)"),
                       ({"JAX_PROCESS_ID": "x"}, "not an integer"),
                       ({"JAX_COORDINATOR_ADDRESS": "10.0.0.1"}, "host:port")):
        with pytest.raises(ValueError, match=match):
            distributed_args({**jax_env, **bad})
    # srun tasks and mpirun: jax reads their variables itself.
    slurm = {"SLURM_JOB_ID": "7", "SLURM_STEP_NODELIST": "node[01-02]", "SLURM_PROCID": "1",
             "SLURM_LOCALID": "0", "SLURM_NTASKS": "2"}
    assert cluster_env(slurm) == "SLURM" and distributed_args(slurm) == {}
    assert cluster_env({**slurm, "SLURM_NTASKS": "1"}) is None
    assert cluster_env({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "2"}) is None  # not in srun
    assert cluster_env({"OMPI_COMM_WORLD_SIZE": "2"}) == "OMPI"
    assert cluster_env({"COTDRIVE_DISTRIBUTED": "1"}) == "COTDRIVE_DISTRIBUTED"
