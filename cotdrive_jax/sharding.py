"""Data-parallel layout: one mesh axis "data" over every device of every process.

    maybe_initialize_distributed()     # multi-host: before any other jax call
    mesh = data_mesh()
    batch = shard_batch(host_batch, mesh)     # this process's rows -> one global array
    state = jax.device_put(state, replicated(mesh))

Batches are split along their leading axis over "data"; parameters and optimizer state
are replicated. Each process feeds its own rows (its grain shard); the global batch is
`local rows x process_count`.

Multi-host (`jax.distributed.initialize`) is started when any of these is set:
JAX_COORDINATOR_ADDRESS (with JAX_NUM_PROCESSES / JAX_PROCESS_ID, jax's own variables),
SLURM_JOB_ID with SLURM_NTASKS > 1 (jax reads SLURM's variables itself), or
OMPI_COMM_WORLD_SIZE > 1 (Open MPI, mpirun). On a TPU pod slice jax finds the cluster
itself; set COTDRIVE_DISTRIBUTED=1 to force the call there (0 disables it everywhere).
"""

from __future__ import annotations

import logging
import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

log = logging.getLogger(__name__)

DATA = "data"


def cluster_env(environ=None) -> str | None:
    """Which cluster variables are present (None: a single process)."""
    env = os.environ if environ is None else environ
    force = env.get("COTDRIVE_DISTRIBUTED")
    if force == "0":
        return None
    if force == "1":
        return "COTDRIVE_DISTRIBUTED"
    if env.get("JAX_COORDINATOR_ADDRESS"):
        return "JAX_COORDINATOR_ADDRESS"
    if env.get("SLURM_JOB_ID") and int(env.get("SLURM_NTASKS", "1")) > 1:
        return "SLURM"
    if int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1:
        return "OMPI"
    return None


_initialized = False


def maybe_initialize_distributed() -> bool:
    """`jax.distributed.initialize()` once when cluster variables are present."""
    global _initialized
    which = cluster_env()
    if which is None or _initialized:
        return _initialized
    kw = {}
    if which == "JAX_COORDINATOR_ADDRESS":
        kw = {"coordinator_address": os.environ["JAX_COORDINATOR_ADDRESS"]}
        if "JAX_NUM_PROCESSES" in os.environ:
            kw["num_processes"] = int(os.environ["JAX_NUM_PROCESSES"])
        if "JAX_PROCESS_ID" in os.environ:
            kw["process_id"] = int(os.environ["JAX_PROCESS_ID"])
    log.info("jax.distributed.initialize (%s)", which)
    jax.distributed.initialize(**kw)
    _initialized = True
    return True


def data_mesh(devices=None) -> Mesh:
    """A 1-D mesh named "data" over `devices` (default: every device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (DATA,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(DATA))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def check_batch_size(global_batch: int, mesh: Mesh, what: str = "batch size") -> None:
    n = mesh.devices.size
    if global_batch % n:
        raise ValueError(f"{what} {global_batch} is not divisible by the {n} devices of the "
                         f"mesh; choose a multiple of {n}")
    if global_batch % jax.process_count():
        raise ValueError(f"{what} {global_batch} is not divisible by the "
                         f"{jax.process_count()} processes")


def local_batch_size(global_batch: int) -> int:
    return global_batch // jax.process_count()


def shard_batch(batch: dict[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """This process's rows of every field -> global arrays sharded over "data"."""
    sharding = batch_sharding(mesh)
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)
    return {k: jax.make_array_from_process_local_data(sharding, v) for k, v in batch.items()}


def to_host(x) -> np.ndarray:
    """A (possibly multi-process) global array -> the whole numpy array on every host."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def shard_global_batch(batch: dict[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """A batch every process holds whole (evaluation) -> global arrays over "data": each
    process contributes its contiguous block of rows."""
    if jax.process_count() == 1:
        return jax.device_put(batch, batch_sharding(mesh))
    n, p, i = len(next(iter(batch.values()))), jax.process_count(), jax.process_index()
    rows = slice(i * n // p, (i + 1) * n // p)
    return shard_batch({k: v[rows] for k, v in batch.items()}, mesh)
