"""`ArraySource`: random access to one split's windows held as arrays (grain's protocol).

    src = ArraySource.from_dir(DIR, "train")    # the memory-mapped store files of a split
    src = ArraySource(arrays, task=task)        # any dict of equal-length arrays
    len(src); src[i]; src.gather(indices)

`data.pipeline.make_loader` batches it; `data.tfds_builders` returns an empty one for a
split built from zero windows; `data.forecast_inputs.ForecastSource` extends it with text
features.
"""

from __future__ import annotations

import os

import numpy as np

from cotdrive_jax.data import store
from cotdrive_jax.data import tasks as tasks_lib


class ArraySource:
    """In-memory random-access source over one split's arrays (grain's protocol).

    `len(src)`; `src[i]` -> {field: np.ndarray of the per-window shape} (views into the
    arrays; scalar fields as 0-d arrays); `src.gather(indices)` -> {field: array with a
    leading batch axis} (copies). Built from a path (`from_dir`) it pickles as that path,
    so grain worker processes reload it instead of receiving the arrays.
    """

    def __init__(self, arrays: dict[str, np.ndarray], *,
                 task: tasks_lib.TaskSpec | None = None):
        if not arrays:
            raise ValueError("ArraySource needs at least one array")
        lengths = {k: len(v) for k, v in arrays.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"arrays differ in length: {lengths}")
        if task is not None:
            _check_schema(arrays, task)
        # Arrays (memory maps included) as they are; array-likes that read on demand
        # (forecast_inputs.FeatureColumn) stay lazy.
        self._arrays = {k: np.ascontiguousarray(v) if isinstance(v, np.ndarray)
                        and not isinstance(v, np.memmap) else v for k, v in arrays.items()}
        self._len = next(iter(lengths.values()))
        self._dir: tuple[str, str] | None = None

    @classmethod
    def from_dir(cls, root: str | os.PathLike, split: str) -> ArraySource:
        """The windows of `root/windows/{split}/` (memory maps), checked against the task."""
        task = store.task_from_meta(store.load_meta(root))
        src = cls(store.load_split(root, split), task=task)
        src._dir = (str(root), split)
        return src

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        return self._arrays

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, index) -> dict[str, np.ndarray]:
        i = int(index)
        if not -self._len <= i < self._len:
            raise IndexError(f"window {i} out of range for {self._len} windows")
        return {k: v[i, ...] for k, v in self._arrays.items()}

    def gather(self, indices) -> dict[str, np.ndarray]:
        idx = np.asarray(indices, np.int64)
        return {k: v[idx] for k, v in self._arrays.items()}

    def __repr__(self) -> str:
        where = f"{self._dir[0]}:{self._dir[1]}" if self._dir else "memory"
        return f"ArraySource({where}, {self._len} windows, {len(self._arrays)} fields)"

    def __getstate__(self):
        if self._dir is not None:
            return {"_dir": self._dir}
        return self.__dict__

    def __setstate__(self, state):
        if "_arrays" in state:
            self.__dict__.update(state)
        else:
            self.__dict__.update(ArraySource.from_dir(*state["_dir"]).__dict__)

def _check_schema(arrays: dict[str, np.ndarray], task: tasks_lib.TaskSpec) -> None:
    schema = tasks_lib.window_schema(task)
    missing = sorted(set(schema) - set(arrays))
    if missing:
        raise ValueError(f"windows are missing fields {missing}")
    for k, (shape, dtype) in schema.items():
        a = arrays[k]
        if a.shape[1:] != shape or a.dtype != dtype:
            raise ValueError(f"field {k!r}: per-window {a.shape[1:]} {a.dtype}, "
                             f"schema says {shape} {dtype}")
