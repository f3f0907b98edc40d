"""Prepared windows + cached text features -> the forecaster's batches.

    src = forecast_source(windows_dir, text_dir, "train")   # memory-mapped, picklable
    loader = pipeline.make_loader(src, batch_size=64, shuffle=True, seed=0)

A batch holds the window fields the model and the losses read (MODEL_FIELDS, leading
batch axis) plus

    text_feat (B, D) float32   F_s: the cached max-pooled text-encoder vector of the
                               window's annotation, zeros where the window has none
    text_valid (B,) bool       False where the window has no annotation (a NaN row of
                               the feature table, or a row past its end)

Row i of `<text_dir>/features/<slug>/{split}.npy` belongs to window i of the split
(`data.feature_tables.load_features`); a table shorter than the split (a dataset built
with a limit) leaves the remaining windows unannotated. Fields the model never reads
(ids, world-frame origin, float64 times) stay on the host: `batch_fields` picks the rest.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from cotdrive_jax.data import store
from cotdrive_jax.data import tasks as tasks_lib
from cotdrive_jax.data.array_source import ArraySource
from cotdrive_jax.data.feature_tables import load_features

log = logging.getLogger(__name__)

# Window fields that travel to the device (model inputs and loss targets).
MODEL_FIELDS = ("hist", "hist_valid", "lane_valid", "agent_valid", "agent_type",
                "agent_size", "lane_known", "fut", "fut_valid", "lat", "lon")
TEXT_FIELDS = ("text_feat", "text_valid")


class FeatureColumn:
    """text_feat of N windows, read from a memory-mapped (rows, D) feature table on demand.

    Indexing (an integer array, a slice or an int) gives float32 rows with zeros where
    the table has NaN (no annotation) or ends before the window; `np.asarray` makes the
    whole column (chunk by chunk). The table stays on disk: 6M windows of 384-d features
    are 9 GB, which a training process must not hold.
    """

    def __init__(self, table: np.ndarray, num_windows: int):
        self.table, self.n = table, int(num_windows)
        self.shape = (self.n, int(table.shape[1]))
        self.dtype = np.dtype(np.float32)
        self.ndim = 2

    def __len__(self) -> int:
        return self.n

    def _positions(self, index) -> np.ndarray:
        """Window positions of an int, slice or integer array (numpy's rules for negative
        and out-of-range indices), without building an index of all N windows."""
        if isinstance(index, tuple):  # src[i, ...] from ArraySource.__getitem__
            rest = index[1:]
            if any(r is not Ellipsis and r != slice(None) for r in rest):
                raise IndexError(f"FeatureColumn takes one index, got {index!r}")
            index = index[0]
        if isinstance(index, slice):
            return np.arange(*index.indices(self.n))
        idx = np.asarray(index)
        if idx.dtype == bool:
            if idx.shape != (self.n,):
                raise IndexError(f"boolean index of shape {idx.shape} for {self.n} windows")
            return np.flatnonzero(idx)
        idx = idx.astype(np.int64)
        if ((idx < -self.n) | (idx >= self.n)).any():
            raise IndexError(f"window index out of range for {self.n} windows")
        return np.where(idx < 0, idx + self.n, idx)

    def __getitem__(self, index) -> np.ndarray:
        idx = self._positions(index)
        scalar = idx.ndim == 0
        idx = np.atleast_1d(idx)
        out = np.zeros((len(idx), self.shape[1]), np.float32)
        inside = idx < len(self.table)
        if inside.any():
            rows = np.asarray(self.table[idx[inside]], np.float32)
            ok = np.isfinite(rows).all(1)
            out[np.flatnonzero(inside)[ok]] = rows[ok]
        return out[0] if scalar else out

    def __array__(self, dtype=None, copy=None):
        out = np.concatenate([self[s:s + 65_536] for s in range(0, max(self.n, 1), 65_536)]
                             ) if self.n else np.zeros(self.shape, np.float32)
        return out.astype(dtype) if dtype is not None else out


def text_features(text_dir: str | Path, split: str, num_windows: int, *,
                  slug: str | None = None) -> tuple[FeatureColumn | np.ndarray, np.ndarray]:
    """(text_feat (N, D) float32 with zeros where missing, text_valid (N,) bool).

    text_feat is a `FeatureColumn` over the memory-mapped table (rows read on demand);
    text_valid is read in chunks (N bools)."""
    base = Path(text_dir) / "features"
    if slug and not (base / slug).is_dir():
        found = sorted(p.name for p in base.iterdir() if p.is_dir()) if base.is_dir() else []
        raise FileNotFoundError(f"{base / slug}: no features for data.feature_slug={slug!r}; "
                                f"{base} holds {found or 'none'}")
    try:
        table = load_features(text_dir, split, slug=slug or None, mmap=True)
    except FileNotFoundError:
        # A text dataset built for some splits only (build_dataset --split ...): this
        # split's windows are unannotated. Training without any train features would
        # silently be the no-language ablation, so there (and with no feature table at
        # all) the error stands.
        if split == "train" or not list(base.glob("*/*.npy")):
            raise
        log.warning("%s: no %s features; its %d windows count as unannotated", text_dir,
                    split, num_windows)
        return (np.zeros((num_windows, _feature_dim(text_dir, slug)), np.float32),
                np.zeros(num_windows, bool))
    if table.ndim != 2:
        raise ValueError(f"{text_dir}: {split} features have shape {table.shape}, "
                         f"expected (windows, dim)")
    if len(table) > num_windows:
        raise ValueError(f"{text_dir}: {split} features have {len(table)} rows but the split "
                         f"has {num_windows} windows: text and windows do not belong together")
    valid = np.zeros(num_windows, bool)
    for s in range(0, len(table), 65_536):
        rows = table[s:s + 65_536]
        valid[s:s + len(rows)] = np.isfinite(rows).all(1)
    return FeatureColumn(table, num_windows), valid


def _feature_dim(text_dir: str | Path, slug: str | None) -> int:
    base = Path(text_dir) / "features"
    tables = sorted((base / slug).glob("*.npy") if slug else base.glob("*/*.npy"))
    return int(np.load(tables[0], mmap_mode="r").shape[1])


def forecast_arrays(windows_dir: str | Path, text_dir: str | Path | None, split: str, *,
                    slug: str | None = None, text_dim: int | None = None,
                    all_fields: bool = False,
                    random_access: bool = False) -> dict[str, np.ndarray]:
    """The split's model fields (every field with `all_fields`) plus text_feat/text_valid.

    text_dir None: no language input (text_valid all False, zeros of `text_dim`).
    random_access: the memory maps (windows and features) will be read in random order
    (training batches): readahead off (`store.advise_random`).
    """
    arrays = store.load_split(windows_dir, split)
    n = len(arrays["lat"])
    out = dict(arrays) if all_fields else {k: arrays[k] for k in MODEL_FIELDS}
    if text_dir is None:
        if text_dim is None:
            raise ValueError("text_dim is needed when there is no text folder")
        out["text_feat"] = FeatureColumn(np.zeros((0, text_dim), np.float32), n)  # zeros
        out["text_valid"] = np.zeros(n, bool)
    else:
        out["text_feat"], out["text_valid"] = text_features(text_dir, split, n, slug=slug)
    if random_access:
        store.advise_random([*out.values(), getattr(out["text_feat"], "table", None)])
    return out


def in_memory(arrays: dict) -> dict:
    """The memory-mapped window fields copied into memory (features stay read on demand:
    a 384-d table of 6M windows is 9 GB)."""
    return {k: np.array(v) if isinstance(v, np.memmap) else v for k, v in arrays.items()}


class ForecastSource(ArraySource):
    """An ArraySource over `forecast_arrays(...)`: memory-mapped window fields and text
    features read on demand. It pickles as its arguments, so a grain worker process
    reopens the files instead of receiving arrays."""

    def __init__(self, windows_dir: str | Path, text_dir: str | Path | None, split: str,
                 **kw):
        super().__init__(forecast_arrays(windows_dir, text_dir, split, **kw))
        self._args = (str(windows_dir), None if text_dir is None else str(text_dir), split,
                      kw)

    def __getstate__(self):
        return {"_args": self._args}

    def __setstate__(self, state):
        windows_dir, text_dir, split, kw = state["_args"]
        self.__init__(windows_dir, text_dir, split, **kw)

    def __repr__(self) -> str:
        return f"ForecastSource({self._args[0]}:{self._args[2]}, {len(self)} windows)"


def forecast_source(windows_dir: str | Path, text_dir: str | Path | None, split: str,
                    **kw) -> ForecastSource:
    """A `ForecastSource` of the split (memory-mapped; pickles as its arguments)."""
    return ForecastSource(windows_dir, text_dir, split, **kw)


def task_of(windows_dir: str | Path) -> tasks_lib.TaskSpec:
    return store.task_from_meta(store.load_meta(windows_dir))


def batch_fields(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The fields of a (possibly full) window batch that go to the device."""
    return {k: batch[k] for k in (*MODEL_FIELDS, *TEXT_FIELDS)}


def pad_batch(batch: dict[str, np.ndarray], size: int) -> tuple[dict[str, np.ndarray], int]:
    """Fill a short last batch up to `size` rows by repeating its rows (so every padded
    row is a real, finite window); returns (batch, number of real rows)."""
    n = len(next(iter(batch.values())))
    if n == size:
        return batch, n
    if n > size or n == 0:
        raise ValueError(f"cannot pad a batch of {n} rows to {size}")
    idx = np.arange(size) % n
    return {k: v[idx] for k, v in batch.items()}, n


def spread_subset(arrays: dict[str, np.ndarray], limit: int) -> dict[str, np.ndarray]:
    """`limit` windows spread evenly over the split (all of them when limit is 0 or more
    than there are): a quick validation that still sees every part of the recordings.
    A subset is read into memory (`limit` windows); the whole split stays as it is
    (memory-mapped fields, features read on demand), so validating on all of a
    full-size val split streams it batch by batch instead of loading it."""
    n = len(next(iter(arrays.values())))
    if not limit or limit >= n:
        return dict(arrays)
    idx = np.linspace(0, n - 1, int(limit)).round().astype(np.int64)
    return {k: v[idx] for k, v in arrays.items()}


def iter_eval_batches(arrays: dict[str, np.ndarray], batch_size: int, *,
                      limit: int = 0):
    """Yield (padded batch, real rows, start index) over the arrays in order
    (`limit`: only the first `limit` windows)."""
    n = len(next(iter(arrays.values())))
    if limit:
        n = min(n, limit)
    for start in range(0, n, batch_size):
        stop = min(start + batch_size, n)
        batch = {k: v[start:stop] for k, v in arrays.items()}
        batch, real = pad_batch(batch, batch_size)
        yield batch, real, start
