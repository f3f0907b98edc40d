"""TFDS ArrayRecord copy of prepared windows, written shard by shard (no TensorFlow).

`build_tfds(prepared_dir)` streams `DIR/windows/{split}/` (see `store.py`) into ArrayRecord
shards of `shard_windows` records and registers them with
`tfds.folder_dataset.write_metadata`, so `tfds.builder_from_directory(...).as_data_source`
gives random access for grain. No TFDS `download_and_prepare`: its shuffler spills past
an in-memory buffer through `tf.io.gfile`, which needs TensorFlow; the records keep the
windows' order (record i of a split is window i) and grain shuffles at read time.

Records are `tf.train.Example`s with one raw-bytes feature per field
(`Tensor(encoding=BYTES)`: exact for every dtype, float64 and bool included). Every field
has a fixed size, so every record has the same layout: a constant prefix before each
field's bytes. `_RecordLayout` writes a chunk of windows as one (windows, record bytes)
uint8 array by placing the prefixes and each field's bytes at fixed columns (no Python
work per window), and `BatchReader` reads a batch back the same way, checking the
prefixes, with a protobuf parse as the fallback for records of any other layout.

Layout: the finished directory (`dataset_info.json`, `features.json`,
`cotdrive_windows-{split}.array_record-NNNNN-of-MMMMM`) is `out_dir`, by default
`DIR/tfds`. It is built in a temporary directory beside it and swapped into place only
when every split is written, so a crash never leaves a half-built dataset. Splits without
windows are listed in the metadata (`empty_splits`) and read back as empty sources.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from pathlib import Path

import numpy as np
import tensorflow_datasets as tfds
from array_record.python.array_record_module import ArrayRecordWriter

from cotdrive_jax.data import store
from cotdrive_jax.data import tasks as tasks_lib
from cotdrive_jax.io_utils import atomic_dir

DATASET_NAME = "cotdrive_windows"
VERSION = "1.0.0"
FILE_FORMAT = "array_record"
SHARD_WINDOWS = 65_536  # records per ArrayRecord shard (~270 MB of highway windows)


Specs = dict[str, tuple[tuple[int, ...], np.dtype]]


def window_features(specs: Specs | tasks_lib.TaskSpec) -> tfds.features.FeaturesDict:
    """One fixed-shape raw-bytes Tensor per field (a TaskSpec means its window_schema)."""
    if isinstance(specs, tasks_lib.TaskSpec):
        specs = tasks_lib.window_schema(specs)
    return tfds.features.FeaturesDict({
        name: tfds.features.Tensor(shape=tuple(shape), dtype=np.dtype(dtype),
                                   encoding=tfds.features.Encoding.BYTES)
        for name, (shape, dtype) in specs.items()
    })


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | 0x80 if n else b)
        if not n:
            return bytes(out)


def _field(tag: int, payload_len: int) -> bytes:
    """Protobuf key (length-delimited field `tag`) and length."""
    return bytes([tag << 3 | 2]) + _varint(payload_len)


class _RecordLayout:
    """The fixed byte layout of one window's tf.train.Example (see the module docstring).

    Example{features(1): Features{feature(1): map entry{key(1): name, value(2):
    Feature{bytes_list(1): BytesList{value(1): raw}}}}}, one entry per field in sorted
    name order.
    """

    def __init__(self, specs: Specs):
        self.fields = sorted(specs)
        self.specs = {k: (tuple(specs[k][0]), np.dtype(specs[k][1])) for k in self.fields}
        self.sizes = {k: int(np.prod(shape, dtype=np.int64)) * dt.itemsize
                      for k, (shape, dt) in self.specs.items()}
        entries = []
        for k in self.fields:
            raw = self.sizes[k]
            blist = _field(1, raw)  # BytesList.value
            feature = _field(1, len(blist) + raw)  # Feature.bytes_list
            key = _field(1, len(k.encode())) + k.encode()
            value = _field(2, len(feature) + len(blist) + raw)
            entry_len = len(key) + len(value) + len(feature) + len(blist) + raw
            entries.append((_field(1, entry_len) + key + value + feature + blist, raw))
        features_len = sum(len(p) + r for p, r in entries)
        # The record with every field's bytes zero: the constant prefixes in place.
        parts = [_field(1, features_len)]  # Example.features
        self.offsets: dict[str, int] = {}
        pos = len(parts[0])
        for k, (prefix, raw) in zip(self.fields, entries, strict=True):
            parts += [prefix, bytes(raw)]
            self.offsets[k] = pos + len(prefix)
            pos += len(prefix) + raw
        self.template = np.frombuffer(b"".join(parts), np.uint8)
        self.length = len(self.template)
        self._mask = np.ones(self.length, bool)  # True on the constant bytes
        for k in self.fields:
            self._mask[self.offsets[k]:self.offsets[k] + self.sizes[k]] = False

    def encode(self, arrays: dict[str, np.ndarray]) -> np.ndarray:
        """(windows, length) uint8: one serialized Example per row."""
        n = len(arrays[self.fields[0]])
        out = np.broadcast_to(self.template, (n, self.length)).copy()
        for k in self.fields:
            shape, dt = self.specs[k]
            a = np.ascontiguousarray(arrays[k], dtype=dt)
            if a.shape != (n, *shape):
                raise ValueError(f"field {k!r}: got {a.shape}, expected {(n, *shape)}")
            out[:, self.offsets[k]:self.offsets[k] + self.sizes[k]] = \
                a.reshape(n, -1).view(np.uint8)
        return out

    def decode(self, records: list[bytes]) -> dict[str, np.ndarray] | None:
        """The batch as arrays, or None where a record is not of this layout."""
        n = len(records)
        if any(len(r) != self.length for r in records):
            return None
        buf = np.frombuffer(b"".join(records), np.uint8).reshape(n, self.length)
        if n and not (buf[:, self._mask] == self.template[self._mask]).all():
            return None
        return {k: np.ascontiguousarray(buf[:, self.offsets[k]:self.offsets[k] + self.sizes[k]])
                .view(self.specs[k][1]).reshape(n, *self.specs[k][0]) for k in self.fields}


def build_tfds(prepared_dir: str | os.PathLike, *, out_dir: str | os.PathLike | None = None,
               task: tasks_lib.TaskSpec | None = None,
               splits: tuple[str, ...] = tasks_lib.SPLITS,
               shard_windows: int = SHARD_WINDOWS, chunk: int = 8192) -> Path:
    """Write the windows of `prepared_dir` as a TFDS ArrayRecord dataset; return its dir.

    The returned directory is what `load_tfds_source` / `tfds.builder_from_directory`
    take. An existing build at `out_dir` is replaced only once the new one is complete.
    Memory: one chunk of `chunk` windows at a time.
    """
    prepared_dir = Path(prepared_dir)
    out_dir = Path(out_dir) if out_dir is not None else prepared_dir / "tfds"
    meta = store.load_meta(prepared_dir) if (prepared_dir / "meta.json").exists() else {}
    if task is None and "task" in meta:
        task = store.task_from_meta(meta)
    counts = {split: store.split_len(prepared_dir, split) for split in splits}
    if not any(counts.values()):
        raise ValueError(f"{prepared_dir}: no windows in any of the splits {list(counts)}")
    if task is not None:
        specs: Specs = tasks_lib.window_schema(task)
        name = task.name
    else:
        first = store.load_split(prepared_dir, next(s for s, n in counts.items() if n))
        specs = {k: (v.shape[1:], v.dtype) for k, v in first.items()}
        name = "windows"
    layout = _RecordLayout(specs)
    absl_logger = logging.getLogger("absl")  # tfds logs INFO lines while registering
    level = absl_logger.level
    absl_logger.setLevel(logging.ERROR)
    try:
        with atomic_dir(out_dir) as tmp:
            infos = []
            for split, n in counts.items():
                if n:
                    infos.append(_write_split(prepared_dir, split, n, tmp, layout, specs,
                                              shard_windows, chunk))
            description = (json.dumps(dataclasses.asdict(task), sort_keys=True)
                           if task is not None else "fields inferred from the arrays")
            tfds.folder_dataset.write_metadata(
                data_dir=tmp, features=window_features(specs), split_infos=infos,
                version=VERSION, filename_template=_template(tmp), check_data=False,
                description=f"CoT-Drive prepared windows ({meta.get('source', '?')}), "
                            f"config {name}: {description}",
                disable_shuffling=True,
                metadata=tfds.core.MetadataDict(
                    task=dataclasses.asdict(task) if task is not None else None,
                    source=meta.get("source"),
                    empty_splits=[s for s, n in counts.items() if n == 0]))
    finally:
        absl_logger.setLevel(level)
    return out_dir


def _template(data_dir: Path) -> tfds.core.ShardedFileTemplate:
    return tfds.core.ShardedFileTemplate(
        data_dir=data_dir, template="{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
        dataset_name=DATASET_NAME, filetype_suffix=FILE_FORMAT)


def _write_split(prepared_dir: Path, split: str, n: int, out: Path, layout: _RecordLayout,
                 specs: Specs, shard_windows: int, chunk: int) -> tfds.core.SplitInfo:
    num_shards = -(-n // shard_windows)
    template = _template(out).replace(split=split)
    lengths: list[int] = []
    arrays = store.load_split(prepared_dir, split)
    _check_arrays(arrays, specs, split)
    for shard in range(num_shards):
        lo, hi = shard * shard_windows, min(n, (shard + 1) * shard_windows)
        path = template.sharded_filepath(shard_index=shard, num_shards=num_shards)
        writer = ArrayRecordWriter(os.fspath(path), "group_size:1")
        try:
            for s in range(lo, hi, chunk):
                part = {k: np.asarray(v[s:min(hi, s + chunk)]) for k, v in arrays.items()}
                for row in layout.encode(part):
                    writer.write(row.tobytes())
        finally:
            writer.close()
        lengths.append(hi - lo)
    return tfds.core.SplitInfo(name=split, shard_lengths=lengths,
                               num_bytes=n * layout.length, filename_template=template)


def _check_arrays(arrays: dict[str, np.ndarray], specs: Specs, split: str) -> None:
    missing = [k for k in specs if k not in arrays]
    if missing:
        raise ValueError(f"split {split!r} is missing fields {missing}")
    n = len(next(iter(arrays.values())))
    for k, (shape, dtype) in specs.items():
        a = arrays[k]
        if a.shape != (n, *shape) or a.dtype != dtype:
            raise ValueError(f"split {split!r} field {k!r}: got {a.shape} {a.dtype}, "
                             f"expected {(n, *shape)} {dtype}")


def load_tfds_source(tfds_dir: str | os.PathLike, split: str):
    """Random-access source (len, [i] -> dict of numpy arrays) for one split."""
    tfds_dir = Path(tfds_dir)
    if not (tfds_dir / "dataset_info.json").exists():
        raise FileNotFoundError(f"{tfds_dir}: no TFDS build here (run build_tfds first)")
    builder = tfds.builder_from_directory(tfds_dir)
    if split not in builder.info.splits:
        empty = (builder.info.metadata or {}).get("empty_splits") or []
        if split in empty:
            # Built from zero windows: an empty in-memory source with the right fields.
            from cotdrive_jax.data.pipeline import ArraySource

            return ArraySource({name: np.zeros((0, *f.shape), f.np_dtype)
                                for name, f in builder.info.features.items()})
        raise ValueError(f"{tfds_dir}: no split {split!r}; have "
                         f"{sorted(builder.info.splits) + sorted(empty)}")
    return builder.as_data_source(split=split)


class BatchReader:
    """Reads a batch of windows from a TFDS source of raw-bytes tensors, fast.

    `reader(indices)` -> {field: array (len(indices), *shape)}, equal to stacking
    `source[i]` but without tfds's per-feature Python decoding (~15x faster): the
    serialized records come from the source's ArrayRecord reader in one call, each
    tf.train.Example is parsed once (C protobuf), and every field's bytes are joined and
    viewed as one array; records in `build_tfds`'s fixed layout skip the parse and are
    sliced at fixed offsets (`_RecordLayout`). Only for sources whose features are all
    fixed-shape `Tensor(encoding=BYTES)` (what `build_tfds` writes);
    `BatchReader.supports(source)`.
    """

    def __init__(self, source):
        if not self.supports(source):
            raise ValueError(f"{source!r} is not a raw-bytes fixed-shape TFDS source")
        self.source = source
        self.specs = {name: (tuple(f.shape), np.dtype(f.np_dtype))
                      for name, f in source.dataset_info.features.items()}
        self._layout = _RecordLayout(self.specs)

    @staticmethod
    def supports(source) -> bool:
        info = getattr(source, "dataset_info", None)
        if info is None or not hasattr(source, "data_source"):
            return False
        if getattr(source, "decoders", None):
            return False
        try:
            feats = dict(info.features.items())
        except AttributeError:
            return False
        return all(
            isinstance(f, tfds.features.Tensor)
            and f._encoding == tfds.features.Encoding.BYTES
            and all(isinstance(d, int) for d in f.shape)
            for f in feats.values()
        )

    def __call__(self, indices) -> dict[str, np.ndarray]:
        from tensorflow_datasets.proto import tf_example_pb2

        keys = [int(i) for i in indices]
        records = self._read_raw(keys)
        if len(records) != len(keys):
            raise IndexError(f"asked for {len(keys)} records, got {len(records)}")
        fast = self._layout.decode(records)  # build_tfds's fixed layout: no parsing
        if fast is not None:
            return fast
        chunks: dict[str, list[bytes]] = {name: [] for name in self.specs}
        ex = tf_example_pb2.Example()
        for rec in records:
            ex.ParseFromString(rec)
            feat = ex.features.feature
            for name, parts in chunks.items():
                parts.append(feat[name].bytes_list.value[0])
        n = len(keys)
        return {name: np.frombuffer(bytearray().join(chunks[name]), dtype).reshape(n, *shape)
                for name, (shape, dtype) in self.specs.items()}

    def _read_raw(self, keys: list[int]) -> list[bytes]:
        """Serialized records. array_record's public `__getitems__` starts a thread pool
        per call (~4 ms per batch of 64 here); reading each shard's reader directly is
        ~1 ms. Private array_record API, so any mismatch falls back to the public call."""
        ds = self.source.data_source
        try:
            per_reader = ds._split_keys_per_reader(keys)
            out: list = [None] * len(keys)
            for reader_idx, pos_idx in per_reader.items():
                ds._ensure_reader_exists(reader_idx)
                positions = [p for p, _ in pos_idx]
                for rec, (_, i) in zip(ds._readers[reader_idx].read(positions), pos_idx,
                                       strict=True):
                    out[i] = rec
            return out
        except (AttributeError, TypeError):
            return ds.__getitems__(keys)


def task_of_build(tfds_dir: str | os.PathLike) -> tasks_lib.TaskSpec | None:
    """The TaskSpec a build was made for (from its dataset metadata); None if unknown."""
    builder = tfds.builder_from_directory(Path(tfds_dir))
    task = (builder.info.metadata or {}).get("task")
    return tasks_lib.TaskSpec(**task) if task else None


def main(argv=None) -> None:
    import argparse

    p = argparse.ArgumentParser(description="Build the TFDS ArrayRecord copy of prepared "
                                            "windows (DIR/windows/*.npz -> DIR/tfds).")
    p.add_argument("--data", required=True, help="prepared windows directory")
    p.add_argument("--out", default=None, help="builder directory (default DIR/tfds)")
    args = p.parse_args(argv)
    print(build_tfds(args.data, out_dir=args.out))


if __name__ == "__main__":
    main()
