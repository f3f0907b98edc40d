"""On-disk layout of prepared windows: one memory-mappable `.npy` file per field.

    DIR/meta.json                   task spec, source, seed, counts, label histograms
    DIR/windows/{split}/{field}.npy one array per field of tasks.window_schema, windows
                                    along axis 0 (uncompressed, so it memory-maps)
    DIR/tfds/...                    the TFDS ArrayRecord copy of the same windows

Why per-field `.npy`: a split of full highD is ~25 GB. `load_split` returns read-only
memory maps, so a trainer that gathers batches by index holds only what it touches (the
page cache, not the process's anonymous memory), and grain workers reopen the files by
path instead of receiving arrays. `SplitWriter` appends windows chunk by chunk: each
file's `.npy` header is written with room for any window count and rewritten in place
with the final count at `close()`, so a split of any size is written in one pass in
bounded memory. Directories prepared before this layout (`windows/{split}.npz` or
`{split}-NNNNN.npz` shards) are still read.
"""

from __future__ import annotations

import json
import mmap
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cotdrive_jax.data import tasks as tasks_lib
from cotdrive_jax.io_utils import atomic_dir, write_json

# The header's shape holds up to this many digits for the window count (10^15 windows).
_COUNT_DIGITS = 16
CHUNK_WINDOWS = 65_536  # windows per chunk when iterating a split


def split_dir(root: str | Path, split: str) -> Path:
    return Path(root) / "windows" / split


def _legacy_files(root: str | Path, split: str) -> list[Path]:
    single = Path(root) / "windows" / f"{split}.npz"
    if single.exists():
        return [single]
    return sorted((Path(root) / "windows").glob(f"{split}-[0-9][0-9][0-9][0-9][0-9].npz"))


def has_split(root: str | Path, split: str) -> bool:
    return (split_dir(root, split) / "fields.json").exists() or bool(_legacy_files(root, split))


def _missing(root, split):
    return FileNotFoundError(f"{split_dir(root, split)}: no prepared windows for split "
                             f"{split!r} (run python -m cotdrive_jax.data.prepare first)")


# ----------------------------------------------------------------------------- writing


def _header(dtype: np.dtype, shape: tuple[int, ...], count: int) -> bytes:
    """A version-1.0 .npy header whose length does not depend on `count`."""
    shape_text = "(" + str(count).rjust(_COUNT_DIGITS) + ", " + \
        "".join(f"{d}, " for d in shape) + ")"
    descr = np.lib.format.dtype_to_descr(np.dtype(dtype))
    head = f"{{'descr': {descr!r}, 'fortran_order': False, 'shape': {shape_text}, }}"
    total = 10 + len(head) + 1
    head += " " * ((-total) % 64) + "\n"
    return b"\x93NUMPY\x01\x00" + len(head).to_bytes(2, "little") + head.encode("latin1")


class SplitWriter:
    """Append windows to a split folder (`split_dir(root, split)`), one .npy per field,
    in bounded memory.

    `append(arrays)` writes a chunk (dict field -> array, same leading length);
    `close()` writes the final counts into the headers and `fields.json`. Until then
    the folder is incomplete; prepare writes inside an atomic temporary directory.
    """

    def __init__(self, directory: str | Path):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.count = 0
        self._files: dict[str, tuple] = {}
        self._fields: list[str] | None = None

    def append(self, arrays: dict[str, np.ndarray]) -> None:
        if not arrays:
            return
        n = len(next(iter(arrays.values())))
        if self._fields is None:
            self._fields = list(arrays)
            for k, v in arrays.items():
                f = open(self.dir / f"{k}.npy", "wb")  # noqa: SIM115 (closed in close())
                f.write(_header(v.dtype, v.shape[1:], 0))
                self._files[k] = (f, v.dtype, v.shape[1:])
        if set(arrays) != set(self._fields):
            raise ValueError(f"{self.dir}: fields {sorted(arrays)} differ from the first "
                             f"chunk's {sorted(self._fields)}")
        for k, v in arrays.items():
            f, dtype, shape = self._files[k]
            if len(v) != n or v.dtype != dtype or v.shape[1:] != shape:
                raise ValueError(f"{self.dir}: field {k!r} chunk {v.shape} {v.dtype}, "
                                 f"expected ({n}, *{shape}) {dtype}")
            f.write(np.ascontiguousarray(v).tobytes())
        self.count += n

    def close(self, schema: dict | None = None) -> None:
        """Finish the files; `schema` (field -> (shape, dtype)) makes an empty split."""
        if self._fields is None and schema:
            self.append({k: np.zeros((0, *shape), dtype) for k, (shape, dtype) in
                         schema.items()})
        for _k, (f, dtype, shape) in self._files.items():
            f.seek(0)
            f.write(_header(dtype, shape, self.count))
            f.flush()
            os.fsync(f.fileno())
            f.close()
        write_json(self.dir / "fields.json", {"count": self.count,
                                              "fields": self._fields or []})


def save_split(root: str | Path, split: str, arrays: dict[str, np.ndarray]) -> Path:
    """Write a whole split at once (atomically: the split folder appears complete)."""
    target = split_dir(root, split)
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_dir(target) as tmp:
        w = SplitWriter(tmp)
        w.append(arrays)
        w.close()
    return target


# ----------------------------------------------------------------------------- reading


def load_split(root: str | Path, split: str, *, mmap: bool = True) -> dict[str, np.ndarray]:
    """The whole split: read-only memory maps (`mmap=True`) or arrays in memory."""
    d = split_dir(root, split)
    if (d / "fields.json").exists():
        fields = json.loads((d / "fields.json").read_text())["fields"]
        return {k: np.load(d / f"{k}.npy", mmap_mode="r" if mmap else None) for k in fields}
    files = _legacy_files(root, split)
    if not files:
        raise _missing(root, split)
    parts = []
    for path in files:
        with np.load(path) as z:
            parts.append({k: z[k] for k in z.files})
    if len(parts) == 1:
        return parts[0]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def advise_random(arrays) -> int:
    """Tell the kernel that these memory maps are read at random: no readahead. Without
    it every page fault of a batch of random windows reads ~128 KB around its 4 KB page;
    at 7M windows (a store larger than the page cache) that cost 17 ms of kernel time a
    batch of 64 and 10x the reads (MADV_RANDOM: 2,067 -> 20,541 windows/s). Returns how
    many maps were advised (0 where the platform has no madvise)."""
    flag = getattr(mmap, "MADV_RANDOM", None)
    done = 0
    for v in arrays.values() if isinstance(arrays, dict) else arrays:
        m = getattr(v, "_mmap", None)  # np.memmap's mmap.mmap; None for in-memory arrays
        if flag is not None and m is not None and hasattr(m, "madvise"):
            m.madvise(flag)
            done += 1
    return done


def iter_split(root: str | Path, split: str,
               chunk: int = CHUNK_WINDOWS) -> Iterator[dict[str, np.ndarray]]:
    """Yield the split `chunk` windows at a time (in-memory copies), in window order."""
    arrays = load_split(root, split)
    n = split_len(root, split)
    if n == 0:
        yield {k: np.asarray(v) for k, v in arrays.items()}
        return
    for s in range(0, n, chunk):
        yield {k: np.array(v[s:s + chunk]) for k, v in arrays.items()}


def split_len(root: str | Path, split: str) -> int:
    """Number of windows in a split, from the metadata only."""
    d = split_dir(root, split)
    if (d / "fields.json").exists():
        return int(json.loads((d / "fields.json").read_text())["count"])
    n = 0
    files = _legacy_files(root, split)
    if not files:
        raise _missing(root, split)
    for path in files:
        with np.load(path) as z:
            if z.files:
                n += len(z["lat"] if "lat" in z.files else z[z.files[0]])
    return n


def save_meta(root: str | Path, meta: dict) -> None:
    write_json(Path(root) / "meta.json", meta)


def load_meta(root: str | Path) -> dict:
    path = Path(root) / "meta.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: not a prepared windows directory")
    return json.loads(path.read_text())


def task_from_meta(meta: dict) -> tasks_lib.TaskSpec:
    return tasks_lib.TaskSpec(**meta["task"])
