"""Data-parallel layout: one mesh axis "data" over every device of every process.

    maybe_initialize_distributed()     # multi-process: before any other jax call
    mesh = data_mesh()
    batch = shard_batch(host_batch, mesh)     # this process's rows -> one global array
    state = replicate(state, mesh)            # process 0's values on every device

Batches are split along their leading axis over "data"; parameters and optimizer state
are replicated. Each process feeds its own rows (its grain shard); the global batch is
`local rows x process_count`.

Several processes (`jax.distributed.initialize`): `maybe_initialize_distributed` starts
them when the environment describes a cluster, checked in this order (`cluster_env`):

  COTDRIVE_DISTRIBUTED=0        never (a single process, whatever else is set)
  JAX_COORDINATOR_ADDRESS       host:port of process 0's coordinator (jax reads this one
                                itself), with JAX_NUM_PROCESSES (the process count, ours)
                                and JAX_PROCESS_ID (this process, 0..N-1, ours; when
                                unset, JOB_COMPLETION_INDEX: a Kubernetes Indexed Job or
                                JobSet pod's index). Every local device is used unless
                                JAX_LOCAL_DEVICE_IDS (jax's, "0,1") picks some; jax's own
                                cluster detection is off. Any launcher: launch/
                                jobset_train.yaml, launch/slurm_train.sbatch, the test.
  SLURM (srun tasks)            SLURM_JOB_ID, SLURM_STEP_NODELIST, SLURM_PROCID and
                                SLURM_LOCALID set and SLURM_NTASKS > 1: jax reads them
                                itself (coordinator on the first node, port from the job
                                id or JAX_COORDINATOR_PORT; one device per process,
                                SLURM_LOCALID, unless JAX_LOCAL_DEVICE_IDS)
  Open MPI (mpirun)             OMPI_COMM_WORLD_SIZE > 1: jax reads OMPI's variables
  COTDRIVE_DISTRIBUTED=1        jax's auto-detection alone: a Cloud TPU pod slice, a
                                Kubernetes pod with the `kubernetes` package, mpi4py, ...

JAX_NUM_PROCESSES=1 (or a 1-task SLURM step) is a single process: no coordinator; no
variables at all is a single process too. COTDRIVE_DISTRIBUTED_TIMEOUT (seconds, default
300) bounds the wait for the other processes at start-up. Every process must get the same
variables (apart from its id), config, data and WORKDIR (shared storage: orbax writes one
checkpoint from all of them).

CPU: cross-process collectives use gloo (`jax_cpu_collectives_implementation`, set here
before the backend starts; JAX_CPU_COLLECTIVES_IMPLEMENTATION=mpi picks MPI). A gloo
collective waits only 30 s for a late peer, so the processes are lined up with `sync`
(a coordination-service barrier, 30 minutes) after anything that may take
them different times (compiling, reading data) and before the next collective;
`agree` / `broadcast_json` exchange small values through the same service.
"""

from __future__ import annotations

import itertools
import json
import logging
import os

import jax
import numpy as np
from jax._src import distributed as jax_distributed
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

log = logging.getLogger(__name__)

DATA = "data"

_SLURM_STEP = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_PROCID", "SLURM_LOCALID")


def _int(env, name: str, default: int | None = None) -> int | None:
    value = env.get(name, "")
    if value.strip() == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{name}={value!r} is not an integer") from None


def cluster_env(environ=None) -> str | None:
    """Which cluster variables are present (None: a single process); module docstring."""
    env = os.environ if environ is None else environ
    force = env.get("COTDRIVE_DISTRIBUTED")
    if force == "0":
        return None
    if env.get("JAX_COORDINATOR_ADDRESS"):
        if _int(env, "JAX_NUM_PROCESSES", 0) == 1:
            return None
        return "JAX_COORDINATOR_ADDRESS"
    if all(env.get(k) for k in _SLURM_STEP) and _int(env, "SLURM_NTASKS", 1) > 1:
        return "SLURM"
    if _int(env, "OMPI_COMM_WORLD_SIZE", 1) > 1:
        return "OMPI"
    if force == "1":
        return "COTDRIVE_DISTRIBUTED"
    return None


def distributed_args(environ=None) -> dict | None:
    """The keyword arguments of `jax.distributed.initialize` for this environment (None:
    a single process). Raises ValueError naming a missing or bad variable."""
    env = os.environ if environ is None else environ
    which = cluster_env(env)
    if which is None:
        return None
    kw: dict = {}
    timeout = _int(env, "COTDRIVE_DISTRIBUTED_TIMEOUT")
    if timeout is not None:
        kw["initialization_timeout"] = timeout
    if which != "JAX_COORDINATOR_ADDRESS":
        return kw  # jax reads SLURM's / Open MPI's / the TPU's variables itself
    address = env["JAX_COORDINATOR_ADDRESS"]
    if ":" not in address:
        raise ValueError(f"JAX_COORDINATOR_ADDRESS={address!r}: give host:port of "
                         f"process 0 (e.g. 10.0.0.1:1234)")
    count = _int(env, "JAX_NUM_PROCESSES")
    pid = _int(env, "JAX_PROCESS_ID")
    if pid is None:
        pid = _int(env, "JOB_COMPLETION_INDEX")  # Kubernetes Indexed Job / JobSet
    if count is None or pid is None:
        missing = [n for n, v in (("JAX_NUM_PROCESSES", count), ("JAX_PROCESS_ID", pid))
                   if v is None]
        raise ValueError(f"JAX_COORDINATOR_ADDRESS is set but {' and '.join(missing)} "
                         f"{'is' if len(missing) == 1 else 'are'} not: every process needs "
                         f"the process count and its own id (0..count-1)")
    if not 0 <= pid < count:
        raise ValueError(f"JAX_PROCESS_ID={pid} is not in [0, JAX_NUM_PROCESSES={count})")
    kw.update(coordinator_address=address, num_processes=count, process_id=pid,
              # every local device (or JAX_LOCAL_DEVICE_IDS, read by jax): do not let a
              # SLURM or Open MPI environment around us pick one device per process
              cluster_detection_method="deactivate")
    return kw


def maybe_initialize_distributed() -> bool:
    """`jax.distributed.initialize(...)` once when cluster variables are present (module
    docstring); True when this is one process of several. Call it before any other jax
    call (jax raises otherwise)."""
    if jax.distributed.is_initialized():
        return True
    kw = distributed_args()
    if kw is None:
        return False
    if not os.environ.get("JAX_CPU_COLLECTIVES_IMPLEMENTATION"):
        # Cross-process collectives on CPU (the default from jax 0.4.3x on, not before;
        # the GPU and TPU backends ignore it).
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    log.info("jax.distributed.initialize (%s): %s", cluster_env(),
             ", ".join(f"{k}={v}" for k, v in kw.items()) or "detected by jax")
    jax.distributed.initialize(**kw)
    log.info("process %d of %d, %d local / %d global devices", jax.process_index(),
             jax.process_count(), jax.local_device_count(), jax.device_count())
    return True


def is_lead() -> bool:
    """Process 0: the one that writes logs, metrics and summaries."""
    return jax.process_index() == 0


# Barriers and small exchanges go through the coordination service (process 0's
# coordinator), not through a compiled collective: a gloo collective gives a late peer
# 30 s (its rendezvous deadline), the coordinator waits as long as told.
BARRIER_TIMEOUT_S = 30 * 60
_keys = itertools.count()  # advances alike on every process: the same calls in order


def _client():
    client = jax_distributed.global_state.client
    if client is None:
        raise RuntimeError("several processes but no jax.distributed client")
    return client


def sync(name: str, timeout_s: float = BARRIER_TIMEOUT_S) -> None:
    """Wait until every process gets here (a no-op with one process)."""
    if jax.process_count() == 1:
        return
    _client().wait_at_barrier(f"cotdrive/{name}/{next(_keys)}", int(timeout_s * 1000))


def allgather_json(name: str, value, timeout_s: float = BARRIER_TIMEOUT_S) -> list:
    """[value of process 0, of process 1, ...] for a small JSON-able value."""
    if jax.process_count() == 1:
        return [value]
    client, key = _client(), f"cotdrive/{name}/{next(_keys)}"
    client.key_value_set(f"{key}/{jax.process_index()}", json.dumps(value))
    return [json.loads(client.blocking_key_value_get(f"{key}/{i}", int(timeout_s * 1000)))
            for i in range(jax.process_count())]


def agree(value, what: str) -> None:
    """Raise ValueError unless every process holds the same JSON-able `value`."""
    values = allgather_json("agree", value)
    if any(v != values[0] for v in values):
        raise ValueError(f"the processes disagree on {what}: {values} (process 0, 1, ...)")


def broadcast_json(name: str, value, timeout_s: float = BARRIER_TIMEOUT_S):
    """Process 0's `value` (small, JSON-able) on every process."""
    if jax.process_count() == 1:
        return value
    client, key = _client(), f"cotdrive/{name}/{next(_keys)}"
    if jax.process_index() == 0:
        client.key_value_set(key, json.dumps(value))
        return value
    return json.loads(client.blocking_key_value_get(key, int(timeout_s * 1000)))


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


def replicate(tree, mesh: Mesh):
    """A pytree of (host-local) arrays -> global arrays replicated over `mesh`.

    One process: device_put. Several: process 0's values, broadcast in one collective
    (not jax.device_put's per-leaf equality check), so every replica starts bit-equal
    even where hosts would initialise differently."""
    sharding = replicated(mesh)
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)
    sync("replicate")  # align first: a gloo collective waits 30 s for a late peer
    host = multihost_utils.broadcast_one_to_all(tree)

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(put, host)


def shard_batch(batch: dict[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """This process's rows of every field -> global arrays sharded over "data"."""
    sharding = batch_sharding(mesh)
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)
    return {k: jax.make_array_from_process_local_data(sharding, v) for k, v in batch.items()}


def to_host(x) -> np.ndarray:
    """A (possibly multi-process) global array -> the whole numpy array on every host."""
    if jax.process_count() > 1:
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
