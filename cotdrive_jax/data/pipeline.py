"""grain input pipeline: prepared windows -> fixed-shape numpy batches.

    source = ArraySource.from_dir(DIR, "train")          # memory-mapped store files
    source = tfds_builders.load_tfds_source(DIR / "tfds", "train")   # or ArrayRecord
    loader = make_loader(source, batch_size=64, shuffle=True, seed=0)
    it = iter(loader)                                    # a grain.DatasetIterator
    batch = next(it)   # {"hist": (64, A, H, F) float32, "hist_valid": (64, A, H) bool, ...}

Every batch is a dict with every field of `tasks.window_schema` (masks included) with a
leading batch axis; with `drop_remainder=True` (the training default) every batch has
exactly `batch_size` rows, so a jitted step sees one shape.

How it works (grain's `MapDataset` API): the pipeline is built over window *indices*
(`MapDataset.range(n)`), shuffled globally with `seed` and reshuffled every epoch
(`shuffle(seed).repeat(num_epochs)`: epoch e uses seed + e), then sharded by striding
(process k of K takes elements k, k+K, ... of that one global order, so shards are
disjoint within every epoch and together cover it; every process must use the same
seed), then batched with grain's `batch`, and only then each batch of indices is
gathered from the source in one call (`ArraySource.gather` fancy-indexes each array;
a TFDS ArrayRecord source reads the batch with `__getitems__`). Gathering per batch
instead of per window keeps Python work per window out of the loop (docs/design.md section 8).

Prefetch: with `worker_count=0` a background thread keeps `prefetch` batches ready
(`grain.experimental.ThreadPrefetchIterDataset`); with `worker_count>0` grain's
`mp_prefetch` runs that many worker processes, each `prefetch` batches ahead (each
worker gets every worker_count-th batch, so the order is the same as with no workers).
Workers unpickle the source: an `ArraySource.from_dir` pickles as its path and reloads
there; a TFDS source pickles as its files.

Checkpointing: the iterator (`iter(loader)`) has `get_state()` -> a small JSON-able dict
and `set_state(state)`; a fresh iterator of an identically built loader, given that
state, yields the batches the first one would have yielded next. With orbax use grain's
`grain.checkpoint.CheckpointHandler` (the same class as `grain.python.
PyGrainCheckpointHandler`) through its args classes `CheckpointSave` / `CheckpointRestore`,
registered with orbax's CheckpointManager when grain is imported; it writes
`process_<i>-of-<n>.json` per process (tested in tests/test_tfds_pipeline.py)::

    import orbax.checkpoint as ocp
    mngr = ocp.CheckpointManager(path)
    mngr.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(train_state),
        data=grain.checkpoint.CheckpointSave(item=it)))
    it = iter(make_loader(...))                          # same arguments
    mngr.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract_state),
        data=grain.checkpoint.CheckpointRestore(item=it)))   # restores `it` in place

(`save_iterator_state` / `restore_iterator_state` below do the same to a JSON file.)
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import grain
import jax
import numpy as np

from cotdrive_jax.data.array_source import ArraySource
from cotdrive_jax.data.tfds_records import BatchReader
from cotdrive_jax.io_utils import atomic_path

# ArraySource lives in data/array_source.py; `pipeline.ArraySource` is the name the
# README's example uses.
__all__ = ["ArraySource", "batches_per_epoch", "default_shard", "make_loader",
           "restore_iterator_state", "save_iterator_state"]


class _GatherBatch(grain.transforms.Map):
    """Batch of window indices -> batch of windows, one source call per batch."""

    def __init__(self, source):
        self.source = source
        self._reader = None

    def __getstate__(self):
        return {"source": self.source, "_reader": None}

    def _fast_reader(self):
        if self._reader is None:
            self._reader = False
            if hasattr(self.source, "dataset_info"):  # a TFDS data source
                if BatchReader.supports(self.source):
                    self._reader = BatchReader(self.source)
        return self._reader

    def map(self, indices: np.ndarray) -> dict[str, np.ndarray]:
        src = self.source
        if hasattr(src, "gather"):
            return src.gather(indices)
        reader = self._fast_reader()
        if reader:
            return reader(indices)
        idx = [int(i) for i in indices]
        if hasattr(src, "__getitems__"):
            rows = src.__getitems__(idx)
        else:
            rows = [src[i] for i in idx]
        return {k: np.stack([np.asarray(r[k]) for r in rows]) for k in rows[0]}


def default_shard() -> tuple[int, int]:
    """(jax.process_index(), jax.process_count())."""

    return jax.process_index(), jax.process_count()


def make_loader(source, *, batch_size: int, shuffle: bool, seed: int = 0,
                num_epochs: int | None = None, shard_index: int | None = None,
                shard_count: int | None = None, worker_count: int = 0, prefetch: int = 2,
                drop_remainder: bool = True, read_threads: int = 0) -> grain.IterDataset:
    """A grain IterDataset of batches of `source` (see the module docstring).

    source: anything with `len` and `[i]` -> dict of arrays (ArraySource, a TFDS data
      source, ...); `gather(indices)` or `__getitems__(list)` is used where present.
    shuffle, seed: global shuffle, a different order every epoch (seed + epoch).
    num_epochs: None repeats forever (the batch count is then effectively unbounded).
      Epochs are concatenated before batching, so with several epochs a batch may hold
      the end of one and the start of the next; the loader yields
      (num_epochs * windows per shard) // batch_size full batches.
    shard_index, shard_count: this process's shard; default jax.process_index() /
      jax.process_count(). With `drop_remainder` and finite epochs every shard is cut to
      the same length so all processes run the same number of steps.
    worker_count: grain worker processes (0: none, a prefetch thread instead).
    prefetch: batches buffered ahead (per worker with workers; 0 disables the thread).
    drop_remainder: drop a last partial batch (training); False keeps it (evaluation).
    read_threads: grain read threads inside each process (ReadOptions.num_threads);
      0 reads in the consuming thread, right for in-memory sources.
    """
    if batch_size <= 0:
        raise ValueError(f"batch_size must be positive, got {batch_size}")
    n = len(source)
    if n == 0:
        raise ValueError("source has no windows")
    if (shard_index is None) != (shard_count is None):
        raise ValueError("give both shard_index and shard_count, or neither")
    if shard_index is None:
        shard_index, shard_count = default_shard()
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"shard_index {shard_index} not in [0, {shard_count})")

    ds = grain.MapDataset.range(n)
    if shuffle:
        ds = ds.shuffle(seed=int(seed) % 2**32)
    # repeat() passes epoch-offset indices down, so the shuffle reseeds every epoch.
    ds = ds.repeat(num_epochs)
    if shard_count > 1:
        total = len(ds)
        ds = ds[shard_index::shard_count]
        if drop_remainder and num_epochs is not None:
            ds = ds[: total // shard_count]
    if drop_remainder and len(ds) < batch_size:
        raise ValueError(f"this shard has {len(ds)} windows, fewer than one batch of "
                         f"{batch_size}")
    ds = ds.batch(batch_size, drop_remainder=drop_remainder)
    ds = ds.map(_GatherBatch(source))
    # read_threads=0: batches are made in the thread that asks for them (no buffer).
    buffer = max(read_threads, prefetch) if read_threads else 0
    it_ds = ds.to_iter_dataset(grain.ReadOptions(num_threads=read_threads,
                                                 prefetch_buffer_size=buffer))
    if worker_count > 0:
        it_ds = it_ds.mp_prefetch(grain.MultiprocessingOptions(
            num_workers=worker_count, per_worker_buffer_size=max(1, prefetch)))
    elif prefetch > 0:
        it_ds = grain.experimental.ThreadPrefetchIterDataset(
            it_ds, prefetch_buffer_size=prefetch)
    return it_ds


def batches_per_epoch(num_windows: int, batch_size: int, *, shard_count: int = 1,
                      drop_remainder: bool = True) -> int:
    """Batches one shard yields per epoch (with num_epochs=1)."""
    per_shard = num_windows // shard_count if drop_remainder else -(-num_windows // shard_count)
    return per_shard // batch_size if drop_remainder else -(-per_shard // batch_size)


def save_iterator_state(iterator, path: str | os.PathLike) -> Path:
    """Write `iterator.get_state()` as JSON (atomically)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(iterator.get_state(), indent=1, sort_keys=True) + "\n")
    return path


def restore_iterator_state(iterator, path: str | os.PathLike) -> Any:
    """`iterator.set_state(...)` from a file written by `save_iterator_state`."""
    iterator.set_state(json.loads(Path(path).read_text()))
    return iterator
