"""Text-encoder features cached per annotation, beside the dataset they belong to.

    python -m cotdrive_jax.text.features --dataset DIR [--encoder FOLDER] [--pool max]
        [--shard K/N | --workers W]

Layout under a dataset folder (one folder per encoder and pool):

    DIR/features/<model-id>-<pool>/
        index.json         encoder id, pool, hidden size and the committed shards
        shards/*.npz       keys (sha256 hex, S64) + vectors (float32 (n, hidden))
        {split}.npy        float32 (N, hidden); row i = the record with index i

A vector's key is sha256(model_id, pool, text), so identical texts are encoded once and
a changed encoder (weights, tokenizer, dtype) never serves stale vectors. Missing texts
are encoded in chunks; each chunk becomes a shard renamed into place only when complete,
so a killed run keeps every shard it finished and a rerun encodes only the rest. A shard
committed just before a kill but not yet listed in index.json is adopted on open.

At full size (text/features.py --shard K/N, --workers W): texts are deduplicated by
their key before encoding (each distinct text once, also within one pass), and process
k of n encodes only the keys with int(key[:16], 16) % n == k, so no two processes encode
the same text; each writes its own shards into the shared cache and, when done,
`done/<k>-of-<n>.json` (with the dataset's fingerprint). Whichever finishes last (or
the --workers parent) assembles {split}.npy streaming into a memory-mapped .npy
(np.lib.format.open_memmap) renamed into place when complete: memory holds one block
of records and a bounded number of cache shards, never an (N, hidden) array.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import json
import logging
import re
import sys
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from cotdrive_jax import cli_logging
from cotdrive_jax.data.feature_tables import load_features
from cotdrive_jax.dtypes import CHOICES as DTYPE_CHOICES
from cotdrive_jax.io_utils import atomic_path, write_json
from cotdrive_jax.text.encoder import load_text_encoder
from cotdrive_jax.text.jsonl import iter_jsonl
from cotdrive_jax.text.shard_workers import parse_shard, run_workers

# load_features (the reader of the tables written here) lives in the data layer, which
# the forecaster's batches read through; it is importable from here too.
__all__ = ["DONE", "INDEX", "SHARDS", "Encoder", "FeatureCache", "encode_dataset",
           "feature_slug", "iter_split", "key_shard", "load_features", "main", "text_key"]

log = logging.getLogger(__name__)

SPLITS = ("train", "val", "test")
INDEX = "index.json"
SHARDS = "shards"
DONE = "done"  # done/<k>-of-<n>.json: encoder shard k of n finished (dataset fingerprint)
FORMAT = 1
LOADED_SHARDS = 32  # cache shards held in memory at once while reading vectors


class Encoder(Protocol):
    """What the cache needs of an encoder (encoder.TextEncoder is one)."""

    model_id: str
    pool: str
    hidden_size: int

    def encode(self, texts: Sequence[str], *, batch_size: int = 64,
               on_batch: Callable[[int], object] | None = None) -> np.ndarray: ...


def feature_slug(model_id: str, pool: str) -> str:
    """File-name-safe folder name of an (encoder, pool) pair."""
    return re.sub(r"[^A-Za-z0-9._+-]+", "-", model_id.replace("@", "-")) + f"-{pool}"


def text_key(model_id: str, pool: str, text: str) -> str:
    h = hashlib.sha256()
    for part in (model_id, pool, text):
        h.update(part.encode("utf-8") + b"\0")  # separators: ("ab","c") != ("a","bc")
    return h.hexdigest()


def _save_npz(path: Path, **arrays: np.ndarray) -> None:
    with atomic_path(path) as tmp, tmp.open("wb") as f:
        np.savez(f, **arrays)  # a file object: np.savez would append ".npz" to a name


class FeatureCache:
    """Content-hash -> vector store for one encoder and pool, in append-only shards."""

    def __init__(self, root: str | Path, encoder: Encoder, *, shard_size: int = 4096,
                 batch_size: int = 64, loaded_shards: int = LOADED_SHARDS):
        if shard_size < 1:
            raise ValueError(f"shard_size={shard_size}: must be >= 1")
        self.root = Path(root)
        self.encoder = encoder
        self.shard_size = shard_size
        self.batch_size = batch_size
        self.model_id, self.pool = encoder.model_id, encoder.pool
        self.hidden = int(encoder.hidden_size)
        self.encoded = 0  # texts this object sent to the encoder (tests, progress reports)
        self._where: dict[str, tuple[str, int]] = {}  # key -> (shard file name, row)
        # shard name -> its vectors, the `loaded_shards` most recently used
        self._vectors: OrderedDict[str, np.ndarray] = OrderedDict()
        self.loaded_shards = max(1, int(loaded_shards))
        self._shards: list[dict] = []
        self._open()

    # --------------------------------------------------------------- index and shards
    def _header(self) -> dict:
        return {"format": FORMAT, "model_id": self.model_id, "pool": self.pool,
                "hidden": self.hidden}

    def _open(self) -> None:
        index_path = self.root / INDEX
        listed: list[dict] = []
        if index_path.exists():
            try:
                index = json.loads(index_path.read_text())
            except json.JSONDecodeError as e:
                raise ValueError(f"{index_path}: not valid JSON ({e}); delete the folder to "
                                 f"rebuild the cache") from e
            header = {k: index.get(k) for k in self._header()}
            if header != self._header():
                raise ValueError(f"{index_path}: cache of {header}, but the encoder is "
                                 f"{self._header()}; use another folder")
            listed = index.get("shards", [])
        shard_dir = self.root / SHARDS
        on_disk = {p.name for p in shard_dir.glob("*.npz")} if shard_dir.is_dir() else set()
        for entry in listed:
            if entry["file"] not in on_disk:
                log.warning("%s: shard %s listed but missing; its texts will be re-encoded",
                            index_path, entry["file"])
                continue
            self._adopt(entry["file"])
        adopted = sorted(on_disk - {e["file"] for e in listed})
        for name in adopted:  # committed by a run killed before it updated index.json
            self._adopt(name)
        if adopted or len(self._shards) != len(listed):
            self._write_index()

    def _adopt(self, name: str) -> None:
        path = self.root / SHARDS / name
        with np.load(path) as z:
            keys, shape = z["keys"], z["vectors"].shape
        if shape != (len(keys), self.hidden):
            raise ValueError(f"{path}: vectors {shape} do not match {len(keys)} keys x "
                             f"hidden {self.hidden}")
        for row, key in enumerate(keys):
            self._where.setdefault(key.decode("ascii"), (name, row))
        self._shards.append({"file": name, "rows": len(keys)})

    def _write_index(self) -> None:
        write_json(self.root / INDEX, {**self._header(), "shards": self._shards})

    def _commit(self, keys: list[str], vectors: np.ndarray) -> None:
        name = f"{uuid.uuid4().hex[:16]}.npz"  # unique: concurrent writers never collide
        _save_npz(self.root / SHARDS / name, keys=np.array(keys, dtype="S64"),
                  vectors=vectors.astype(np.float32))
        self._remember(name, vectors.astype(np.float32))
        for row, key in enumerate(keys):
            self._where[key] = (name, row)
        self._shards.append({"file": name, "rows": len(keys)})
        self._write_index()

    def _remember(self, name: str, vectors: np.ndarray) -> None:
        self._vectors[name] = vectors
        self._vectors.move_to_end(name)
        while len(self._vectors) > self.loaded_shards:
            self._vectors.popitem(last=False)

    def _shard_vectors(self, name: str) -> np.ndarray:
        if name not in self._vectors:
            with np.load(self.root / SHARDS / name) as z:
                self._remember(name, z["vectors"])
        self._vectors.move_to_end(name)
        return self._vectors[name]

    def _encode(self, pending: dict[str, str], bar=None) -> None:
        """Encode {key: text} (distinct keys) and commit them as one shard."""
        keys = list(pending)
        vectors = self.encoder.encode([pending[k] for k in keys], batch_size=self.batch_size,
                                      on_batch=bar.update if bar is not None else None)
        if vectors.shape != (len(keys), self.hidden):
            raise ValueError(f"encoder {self.model_id} returned {vectors.shape} for "
                             f"{len(keys)} texts; expected hidden {self.hidden}")
        self.encoded += len(keys)
        self._commit(keys, np.asarray(vectors, np.float32))

    def add_stream(self, texts: Iterable[str], *, owner: Callable[[str], bool] | None = None,
                   bar=None) -> int:
        """Encode the texts not cached yet, each distinct text once, `shard_size` at a time
        (one shard each), holding only the pending ones; `owner(key)` False skips a text
        (another process's). Returns the texts encoded."""
        before = self.encoded
        pending: dict[str, str] = {}
        for text in texts:
            key = self.key(text)
            if key in self._where or key in pending or (owner is not None and not owner(key)):
                continue
            pending[key] = text
            if len(pending) >= self.shard_size:
                self._encode(pending, bar)
                pending = {}
        if pending:
            self._encode(pending, bar)
        return self.encoded - before

    def vectors_of_keys(self, keys: Sequence[str], where: str = "") -> np.ndarray:
        """float32 (len(keys), hidden) of cached keys; a missing one is an error."""
        out = np.empty((len(keys), self.hidden), np.float32)
        for i, k in enumerate(keys):
            if k not in self._where:
                raise KeyError(f"{where or self.root}: text with key {k[:12]}... is not in "
                               f"the cache (an encoder shard has not finished?)")
            name, row = self._where[k]
            out[i] = self._shard_vectors(name)[row]
        return out

    # ------------------------------------------------------------------------ public
    def key(self, text: str) -> str:
        return text_key(self.model_id, self.pool, text)

    def __len__(self) -> int:
        return len(self._where)

    def __contains__(self, text: str) -> bool:
        return self.key(text) in self._where

    def get_many(self, texts: Sequence[str], *, progress: bool = False) -> np.ndarray:
        """float32 (len(texts), hidden); texts not cached yet are encoded (once each)."""
        keys = [self.key(t) for t in texts]
        missing = dict.fromkeys(k for k in keys if k not in self._where)  # ordered, unique
        if missing:
            text_of = dict(zip(keys, texts, strict=True))
            todo = list(missing)
            bar = None
            if progress:
                from tqdm import tqdm  # why: progress bars only where asked for

                # Per batch (encode's on_batch), with rate and ETA from the first one.
                bar = tqdm(total=len(todo), unit="text", desc=f"encoding ({self.pool})",
                           mininterval=1.0, smoothing=0.1)
            for start in range(0, len(todo), self.shard_size):
                chunk = todo[start: start + self.shard_size]
                self._encode({k: text_of[k] for k in chunk}, bar)
            if bar is not None:
                bar.close()
        return self.vectors_of_keys(keys)


# ------------------------------------------------------------------------------ datasets
def iter_split(path: Path, field: str) -> Iterator[tuple[int, int, str]]:
    """(record number, window index, text) of each record of a dataset split file,
    streaming; errors name the file and record."""
    for n, (_, rec, _) in enumerate(iter_jsonl(path), 1):
        where = f"{path}: record {n} (id {rec.get('id', '?')})"
        index = rec.get("index")
        if not isinstance(index, int) or isinstance(index, bool) or index < 0:
            raise ValueError(f"{where}: 'index' must be a non-negative integer, got {index!r}")
        text = rec.get(field)
        if not isinstance(text, str):
            raise ValueError(f"{where}: field {field!r} must be a string, got "
                             f"{type(text).__name__}")
        yield n, index, text


def key_shard(key: str, n: int) -> int:
    """The encoder shard (of n) that encodes the text with this cache key."""
    return int(key[:16], 16) % n


def _fingerprint(files: dict[str, Path], field: str) -> dict:
    return {"field": field, "files": {s: [p.name, p.stat().st_size, p.stat().st_mtime_ns]
                                      for s, p in files.items()}}


@contextlib.contextmanager
def _locked(root: Path):
    root.mkdir(parents=True, exist_ok=True)
    with (root / ".lock").open("a") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _assemble_split(cache: FeatureCache, path: Path, field: str, out: Path,
                    block: int = 4096) -> dict:
    """OUT = float32 (max index + 1, hidden), row i the vector of the record with index i
    (NaN where none), written into a memory map and renamed into place when complete."""
    rows = records = 0
    for _, index, _ in iter_split(path, field):  # pass 1: the table's size
        rows, records = max(rows, index + 1), records + 1
    first = np.zeros(rows, np.int64)  # record number (1-based) that filled each row
    with atomic_path(out) as tmp:
        table = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32,
                                          shape=(rows, cache.hidden))
        for start in range(0, rows, 65_536):
            table[start:start + 65_536] = np.nan

        def flush(table, idx: list[int], keys: list[str]) -> None:
            if idx:
                table[np.asarray(idx, np.int64)] = cache.vectors_of_keys(keys, str(path))

        idx, keys = [], []
        for n, index, text in iter_split(path, field):  # pass 2: fill, block by block
            if first[index]:
                raise ValueError(f"{path}: record {n}: index {index} already used by record "
                                 f"{int(first[index])}")
            first[index] = n
            idx.append(index)
            keys.append(cache.key(text))
            if len(idx) >= block:
                flush(table, idx, keys)
                idx, keys = [], []
        flush(table, idx, keys)
        table.flush()
        del table
    return {"rows": rows, "records": records, "unannotated_rows": rows - records,
            "source": path.name}


def _encode_worker(job: dict) -> None:
    cli_logging.setup()
    encode_dataset(**job)


def encode_dataset(dataset_dir: str | Path, *, encoder: Encoder | str | None = None,
                   pool: str | None = None, field: str = "annotation",
                   splits: Sequence[str] = SPLITS, batch_size: int = 64,
                   progress: bool = False, dtype: str = "auto",
                   shard: Sequence[int] = (0, 1), workers: int = 1, shard_size: int = 4096,
                   assemble: bool = True) -> dict[str, Path]:
    """Features of every `<dataset_dir>/{split}.jsonl` record -> `features/<slug>/{split}.npy`.

    `encoder` is a loaded encoder, a HF folder, or None (the shipped MiniLM, `dtype`);
    `pool` defaults to the encoder's ("max" when loading). Row i of a split's array is the
    record whose `index` is i; rows of windows the dataset did not annotate (built with a
    limit) are NaN. Returns {split: path} for the splits whose JSONL exists, or {} from a
    shard that leaves the assembly to a shard still running.

    `shard=(k, n)`: encode only the distinct texts whose key falls in shard k (key_shard);
    the last shard to finish assembles. `workers=W`: W spawned processes encode shards
    0..W-1 of W (each loads `encoder` itself: pass a folder, None or a picklable encoder)
    and this process assembles.
    """
    dataset_dir = Path(dataset_dir)
    k, n = (int(x) for x in shard)
    if n < 1 or not 0 <= k < n:
        raise ValueError(f"shard {k}/{n}: need 0 <= K < N")
    if workers > 1 and n > 1:
        raise ValueError("workers runs shards 0..W-1 of W itself; do not also pass a shard")
    if not dataset_dir.is_dir():
        raise FileNotFoundError(f"{dataset_dir}: dataset folder not found")
    files = {s: dataset_dir / f"{s}.jsonl" for s in splits}
    present = {s: p for s, p in files.items() if p.is_file()}
    if not present:
        raise FileNotFoundError(f"{dataset_dir}: none of {[p.name for p in files.values()]}")
    if workers > 1:
        job = dict(dataset_dir=dataset_dir, encoder=encoder, pool=pool, field=field,
                   splits=tuple(splits), batch_size=batch_size, dtype=dtype,
                   shard_size=shard_size, assemble=False)
        run_workers(_encode_worker, [{**job, "shard": (i, workers), "progress": progress
                                      and i == 0} for i in range(workers)])
        n = workers
    if encoder is None or isinstance(encoder, str | Path):
        encoder = load_text_encoder(encoder, pool=pool or "max", dtype=dtype)
    elif pool is not None and pool != encoder.pool:
        raise ValueError(f"pool={pool!r} but the encoder pools with {encoder.pool!r}")
    root = dataset_dir / "features" / feature_slug(encoder.model_id, encoder.pool)
    fingerprint = _fingerprint(present, field)
    if workers <= 1:
        cache = FeatureCache(root, encoder, batch_size=batch_size, shard_size=shard_size)
        marker = root / DONE / f"{k}-of-{n}.json"
        if not (n > 1 and marker.exists() and json.loads(marker.read_text()) == fingerprint):
            bar = None
            if progress:
                from tqdm import tqdm  # why: progress bars only where asked for

                bar = tqdm(unit="text", desc=f"encoding ({encoder.pool})"
                           + (f" shard {k}/{n}" if n > 1 else ""), mininterval=1.0)
            owner = (lambda key: key_shard(key, n) == k) if n > 1 else None
            for path in present.values():
                cache.add_stream((t for _, _, t in iter_split(path, field)), owner=owner,
                                 bar=bar)
            if bar is not None:
                bar.close()
            if n > 1:
                write_json(marker, fingerprint)
    if not assemble:
        return {}
    with _locked(root):
        if n > 1:
            done = [root / DONE / f"{i}-of-{n}.json" for i in range(n)]
            waiting = [i for i, p in enumerate(done)
                       if not p.exists() or json.loads(p.read_text()) != fingerprint]
            if waiting:
                log.info("%s: encoder shard %d/%d done; waiting for shards %s (the last to "
                         "finish assembles)", root, k, n, waiting)
                return {}
        cache = FeatureCache(root, encoder, batch_size=batch_size)  # every shard's vectors
        written: dict[str, Path] = {}
        summary = {}
        for split, path in present.items():
            out = root / f"{split}.npy"
            summary[split] = _assemble_split(cache, path, field, out)
            written[split] = out
            if (missing := summary[split]["unannotated_rows"]):
                log.info("%s: %d of %d rows have no record (NaN)", out, missing,
                         summary[split]["rows"])
        write_json(root / "features.json", {"model_id": encoder.model_id,
                                            "pool": encoder.pool, "hidden": cache.hidden,
                                            "field": field, "splits": summary})
        for p in (root / DONE).glob("*.json") if n > 1 else ():
            p.unlink()
    return written


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Cache text-encoder features of a dataset's "
                                            "annotations (features/<encoder>-<pool>/).")
    p.add_argument("--dataset", type=Path, required=True, help="folder with {split}.jsonl")
    p.add_argument("--encoder", default=None, help="HF folder (default: shipped MiniLM)")
    p.add_argument("--pool", default="max", choices=("max", "mean"))
    p.add_argument("--dtype", default="auto", choices=DTYPE_CHOICES,
                   help="encoder compute dtype (auto: bf16 where the machine has native bf16)")
    p.add_argument("--field", default="annotation", help="record field to encode")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--shard", default="0/1", metavar="K/N",
                   help="encode only the distinct texts of hash shard K of N (a cluster of N "
                        "processes sharing DIR); the last to finish writes {split}.npy")
    p.add_argument("--workers", type=int, default=1,
                   help="encode with W processes on this machine (hash shards 0..W-1 of W)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    cli_logging.setup()
    try:
        shard = parse_shard(args.shard)
        paths = encode_dataset(args.dataset, encoder=args.encoder, pool=args.pool,
                               dtype=args.dtype, field=args.field, batch_size=args.batch_size,
                               progress=not args.no_progress, shard=shard,
                               workers=args.workers)
    except (FileNotFoundError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
    if not paths:
        print(f"{args.dataset}: shard {args.shard} encoded; the last shard to finish writes "
              f"the {{split}}.npy tables")
    for split, path in paths.items():
        print(f"{split}: {path} {np.load(path, mmap_mode='r').shape}")


if __name__ == "__main__":
    main()
