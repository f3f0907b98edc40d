"""Text-encoder features cached per annotation, beside the dataset they belong to.

    python -m cotdrive_jax.text.features --dataset DIR [--encoder FOLDER] [--pool max]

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
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import re
import sys
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from cotdrive_jax import cli_logging
from cotdrive_jax.dtypes import CHOICES as DTYPE_CHOICES
from cotdrive_jax.io_utils import atomic_path, write_json

log = logging.getLogger(__name__)

SPLITS = ("train", "val", "test")
INDEX = "index.json"
SHARDS = "shards"
FORMAT = 1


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


def _save_npy(path: Path, array: np.ndarray) -> None:
    with atomic_path(path) as tmp, tmp.open("wb") as f:
        np.save(f, array)


class FeatureCache:
    """Content-hash -> vector store for one encoder and pool, in append-only shards."""

    def __init__(self, root: str | Path, encoder: Encoder, *, shard_size: int = 4096,
                 batch_size: int = 64):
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
        self._vectors: dict[str, np.ndarray] = {}  # shard name -> its vectors, once loaded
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
        self._vectors[name] = vectors.astype(np.float32)
        for row, key in enumerate(keys):
            self._where[key] = (name, row)
        self._shards.append({"file": name, "rows": len(keys)})
        self._write_index()

    def _shard_vectors(self, name: str) -> np.ndarray:
        if name not in self._vectors:
            with np.load(self.root / SHARDS / name) as z:
                self._vectors[name] = z["vectors"]
        return self._vectors[name]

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
                from tqdm import tqdm

                # Per batch (encode's on_batch), with rate and ETA from the first one.
                bar = tqdm(total=len(todo), unit="text", desc=f"encoding ({self.pool})",
                           mininterval=1.0, smoothing=0.1)
            for start in range(0, len(todo), self.shard_size):
                chunk = todo[start: start + self.shard_size]
                vectors = self.encoder.encode(
                    [text_of[k] for k in chunk], batch_size=self.batch_size,
                    on_batch=bar.update if bar is not None else None)
                if vectors.shape != (len(chunk), self.hidden):
                    raise ValueError(f"encoder {self.model_id} returned {vectors.shape} for "
                                     f"{len(chunk)} texts; expected hidden {self.hidden}")
                self.encoded += len(chunk)
                self._commit(chunk, np.asarray(vectors, np.float32))
            if bar is not None:
                bar.close()
        out = np.empty((len(keys), self.hidden), np.float32)
        for i, k in enumerate(keys):
            name, row = self._where[k]
            out[i] = self._shard_vectors(name)[row]
        return out


# ------------------------------------------------------------------------------ datasets
def _split_texts(path: Path, field: str) -> tuple[np.ndarray, list[str]]:
    """(window indices, texts) of a dataset split file; errors name the file and record."""
    from cotdrive_jax.text.jsonl import read_jsonl

    indices, texts, seen = [], [], {}
    for n, rec in enumerate(read_jsonl(path), 1):
        where = f"{path}: record {n} (id {rec.get('id', '?')})"
        index = rec.get("index")
        if not isinstance(index, int) or isinstance(index, bool) or index < 0:
            raise ValueError(f"{where}: 'index' must be a non-negative integer, got {index!r}")
        text = rec.get(field)
        if not isinstance(text, str):
            raise ValueError(f"{where}: field {field!r} must be a string, got "
                             f"{type(text).__name__}")
        if index in seen:
            raise ValueError(f"{where}: index {index} already used by record {seen[index]}")
        seen[index] = n
        indices.append(index)
        texts.append(text)
    return np.asarray(indices, np.int64), texts


def encode_dataset(dataset_dir: str | Path, *, encoder: Encoder | str | None = None,
                   pool: str | None = None, field: str = "annotation",
                   splits: Sequence[str] = SPLITS, batch_size: int = 64,
                   progress: bool = False) -> dict[str, Path]:
    """Features of every `<dataset_dir>/{split}.jsonl` record -> `features/<slug>/{split}.npy`.

    `encoder` is a loaded encoder, a HF folder, or None (the shipped MiniLM); `pool`
    defaults to the encoder's ("max" when loading). Row i of a split's array is the record
    whose `index` is i; rows of windows the dataset did not annotate (built with a limit)
    are NaN. Returns {split: path} for the splits whose JSONL exists.
    """
    dataset_dir = Path(dataset_dir)
    if not dataset_dir.is_dir():
        raise FileNotFoundError(f"{dataset_dir}: dataset folder not found")
    if encoder is None or isinstance(encoder, str | Path):
        from cotdrive_jax.text.encoder import load_text_encoder

        encoder = load_text_encoder(encoder, pool=pool or "max")
    elif pool is not None and pool != encoder.pool:
        raise ValueError(f"pool={pool!r} but the encoder pools with {encoder.pool!r}")
    files = {s: dataset_dir / f"{s}.jsonl" for s in splits}
    present = {s: p for s, p in files.items() if p.is_file()}
    if not present:
        raise FileNotFoundError(f"{dataset_dir}: none of {[p.name for p in files.values()]}")
    root = dataset_dir / "features" / feature_slug(encoder.model_id, encoder.pool)
    cache = FeatureCache(root, encoder, batch_size=batch_size)
    written: dict[str, Path] = {}
    summary = {}
    for split, path in present.items():
        indices, texts = _split_texts(path, field)
        vectors = cache.get_many(texts, progress=progress)
        rows = int(indices.max()) + 1 if len(indices) else 0
        table = np.full((rows, cache.hidden), np.nan, np.float32)
        table[indices] = vectors
        out = root / f"{split}.npy"
        _save_npy(out, table)
        written[split] = out
        summary[split] = {"rows": rows, "records": len(texts), "unannotated_rows": rows -
                          len(texts), "source": path.name}
        if rows > len(texts):
            log.info("%s: %d of %d rows have no record (NaN)", out, rows - len(texts), rows)
    write_json(root / "features.json", {"model_id": encoder.model_id, "pool": encoder.pool,
                                        "hidden": cache.hidden, "field": field,
                                        "splits": summary})
    return written


def load_features(dataset_dir: str | Path, split: str, *, slug: str | None = None,
                  mmap: bool = False) -> np.ndarray:
    """float32 (N, hidden) features of a split; `slug` picks the encoder folder (needed only
    when features/ holds more than one); `mmap`: a read-only memory map, not a copy."""
    base = Path(dataset_dir) / "features"
    if slug is None:
        found = sorted(p.name for p in base.iterdir() if p.is_dir()) if base.is_dir() else []
        if not found:
            raise FileNotFoundError(f"{base}: no features; run python -m "
                                    f"cotdrive_jax.text.features --dataset {dataset_dir}")
        if len(found) > 1:
            raise ValueError(f"{base}: features of several encoders {found}; pass slug=")
        slug = found[0]
    path = base / slug / f"{split}.npy"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no features for split {split!r}; run python -m "
                                f"cotdrive_jax.text.features --dataset {dataset_dir}")
    return np.load(path, mmap_mode="r" if mmap else None)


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
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    cli_logging.setup()
    from cotdrive_jax.text.encoder import load_text_encoder

    try:
        encoder = load_text_encoder(args.encoder, pool=args.pool, dtype=args.dtype)
        paths = encode_dataset(args.dataset, encoder=encoder, field=args.field,
                               batch_size=args.batch_size, progress=not args.no_progress)
    except (FileNotFoundError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
    for split, path in paths.items():
        print(f"{split}: {path} {np.load(path, mmap_mode='r').shape}")


if __name__ == "__main__":
    main()
