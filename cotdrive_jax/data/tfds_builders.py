"""TFDS ArrayRecord copy of prepared windows, written shard by shard (no TensorFlow).

`build_tfds(prepared_dir)` streams `DIR/windows/{split}/` (see `store.py`) into ArrayRecord
shards of `shard_windows` records and registers them with
`tfds.folder_dataset.write_metadata`, so `tfds.builder_from_directory(...).as_data_source`
gives random access for grain. No TFDS `download_and_prepare`: its shuffler spills past
an in-memory buffer through `tf.io.gfile`, which needs TensorFlow; the records keep the
windows' order (record i of a split is window i) and grain shuffles at read time.

Records are `tf.train.Example`s with one raw-bytes feature per field, all in one fixed
byte layout (data/tfds_records.py: `RecordLayout` writes them, `BatchReader` reads a
batch back without per-feature decoding).

Layout: the finished directory (`dataset_info.json`, `features.json`,
`cotdrive_windows-{split}.array_record-NNNNN-of-MMMMM`) is `out_dir`, by default
`DIR/tfds`. It is built in a temporary directory beside it and swapped into place only
when every split is written, so a crash never leaves a half-built dataset. Splits without
windows are listed in the metadata (`empty_splits`) and read back as empty sources.
"""

from __future__ import annotations

import argparse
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
from cotdrive_jax.data.array_source import ArraySource
from cotdrive_jax.data.tfds_records import BatchReader, RecordLayout, Specs
from cotdrive_jax.io_utils import atomic_dir

DATASET_NAME = "cotdrive_windows"
VERSION = "1.0.0"
FILE_FORMAT = "array_record"
SHARD_WINDOWS = 65_536  # records per ArrayRecord shard (~270 MB of highway windows)

# BatchReader lives in data/tfds_records.py; the tests reach it as tfds_builders.BatchReader.
__all__ = ["BatchReader", "build_tfds", "load_tfds_source", "task_of_build", "window_features"]


def window_features(specs: Specs | tasks_lib.TaskSpec) -> tfds.features.FeaturesDict:
    """One fixed-shape raw-bytes Tensor per field (a TaskSpec means its window_schema)."""
    if isinstance(specs, tasks_lib.TaskSpec):
        specs = tasks_lib.window_schema(specs)
    return tfds.features.FeaturesDict({
        name: tfds.features.Tensor(shape=tuple(shape), dtype=np.dtype(dtype),
                                   encoding=tfds.features.Encoding.BYTES)
        for name, (shape, dtype) in specs.items()
    })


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
    layout = RecordLayout(specs)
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


def _write_split(prepared_dir: Path, split: str, n: int, out: Path, layout: RecordLayout,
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
            return ArraySource({name: np.zeros((0, *f.shape), f.np_dtype)
                                for name, f in builder.info.features.items()})
        raise ValueError(f"{tfds_dir}: no split {split!r}; have "
                         f"{sorted(builder.info.splits) + sorted(empty)}")
    return builder.as_data_source(split=split)


def task_of_build(tfds_dir: str | os.PathLike) -> tasks_lib.TaskSpec | None:
    """The TaskSpec a build was made for (from its dataset metadata); None if unknown."""
    builder = tfds.builder_from_directory(Path(tfds_dir))
    task = (builder.info.metadata or {}).get("task")
    return tasks_lib.TaskSpec(**task) if task else None


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description="Build the TFDS ArrayRecord copy of prepared "
                                            "windows (DIR/windows/*.npz -> DIR/tfds).")
    p.add_argument("--data", required=True, help="prepared windows directory")
    p.add_argument("--out", default=None, help="builder directory (default DIR/tfds)")
    args = p.parse_args(argv)
    print(build_tfds(args.data, out_dir=args.out))


if __name__ == "__main__":
    main()
