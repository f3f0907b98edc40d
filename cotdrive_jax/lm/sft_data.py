"""Stage-1 SFT data: Highway-Text / Urban-Text records -> padded, masked token batches.

Each record's `prompt` (dialogue.student_prompt of the scene) is the user turn and its
`annotation` the assistant turn of one chat (tokenizer.sft_ids). A batch is

    input_ids    (B, L) int32   padded with the pad id (right padding)
    attention_mask (B, L) bool  True = real token
    loss_mask    (B, L) float32 1 where token t is a target (predicted from t-1):
                                every real token after the first (the paper's eq. 10, the
                                merged prompt+answer sequence), or with answer_only only
                                the answer's tokens

with L the smallest of `buckets` that holds the batch's longest sequence, so a jitted
step compiles once per bucket. Batches are fixed size: the last one of an epoch is
filled with empty rows (all-False masks, zero loss weight).

Order (`epoch_batches`): a permutation drawn from (seed, epoch); within windows of
`sort_window` batches the examples are sorted by length (little padding) and the batches
of a window shuffled again. Everything follows from (seed, epoch), so a resumed run
replays the same batches from its saved position.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cotdrive_jax.lm.tokenizer import sft_ids
from cotdrive_jax.text.agreement import spread_indices
from cotdrive_jax.text.jsonl import read_jsonl

log = logging.getLogger(__name__)

DEFAULT_BUCKETS = (128, 256, 384, 512, 768, 1024, 1280, 1536, 2048, 2560, 3072)


@dataclasses.dataclass(frozen=True)
class Example:
    id: str
    ids: np.ndarray  # int32 token ids of prompt + answer
    answer_start: int  # index of the answer's first token

    def __len__(self) -> int:
        return len(self.ids)


def read_records(dataset: str | os.PathLike, split: str, *, limit: int | None = None,
                 field: str = "annotation") -> list[dict]:
    """The split's records (`limit`: that many, spread evenly over the split)."""
    path = Path(dataset)
    path = path / f"{split}.jsonl" if path.is_dir() else path
    if not path.exists():
        raise FileNotFoundError(f"{path}: no text dataset split (build it with python -m "
                                f"cotdrive_jax.text.build_dataset)")
    records = read_jsonl(path)
    for line, r in enumerate(records, 1):
        if not isinstance(r.get("prompt"), str) or not isinstance(r.get(field), str):
            raise ValueError(f"{path}:{line}: record lacks a 'prompt' or '{field}' string")
    if not records:
        raise ValueError(f"{path}: no records")
    if limit is not None and limit < len(records):
        records = [records[int(i)] for i in spread_indices(len(records), limit)]
    return records


def tokenize(records: Sequence[dict], tok, *, max_len: int, field: str = "annotation",
             where: str = "") -> list[Example]:
    """Examples of the records; those longer than `max_len` tokens are left out (logged)."""
    out, skipped = [], 0
    for k, r in enumerate(records):
        ids, start = sft_ids(tok, r["prompt"], r[field])
        if len(ids) > max_len:
            skipped += 1
            continue
        out.append(Example(str(r.get("id", k)), np.asarray(ids, np.int32), start))
    if skipped:
        log.warning("%s: %d of %d records are longer than max_len=%d tokens and are left "
                    "out", where or "dataset", skipped, len(records), max_len)
    if not out:
        raise ValueError(f"{where or 'dataset'}: every record is longer than max_len={max_len}")
    return out


def load_examples(dataset: str | os.PathLike, split: str, tok, *, max_len: int,
                  limit: int | None = None, field: str = "annotation") -> list[Example]:
    records = read_records(dataset, split, limit=limit, field=field)
    return tokenize(records, tok, max_len=max_len, field=field, where=f"{dataset}:{split}")


def bucket_length(n: int, buckets: Sequence[int]) -> int:
    for b in sorted(buckets):
        if n <= b:
            return int(b)
    raise ValueError(f"a sequence of {n} tokens exceeds the largest bucket {max(buckets)}")


def steps_per_epoch(n_examples: int, batch_size: int) -> int:
    return math.ceil(n_examples / batch_size)


def epoch_batches(lengths: Sequence[int], *, batch_size: int, seed: int, epoch: int,
                  sort_window: int = 16, shuffle: bool = True) -> list[np.ndarray]:
    """Index arrays of the epoch's batches (the last may be short)."""
    n = len(lengths)
    if not shuffle:
        order = np.argsort(np.asarray(lengths), kind="stable")
        return [order[i:i + batch_size] for i in range(0, n, batch_size)]
    rng = np.random.default_rng([int(seed), int(epoch)])
    order = rng.permutation(n)
    lengths = np.asarray(lengths)
    batches = []
    span = batch_size * max(1, sort_window)
    for start in range(0, n, span):
        chunk = order[start:start + span]
        chunk = chunk[np.argsort(lengths[chunk], kind="stable")]
        group = [chunk[i:i + batch_size] for i in range(0, len(chunk), batch_size)]
        batches.extend(group[j] for j in rng.permutation(len(group)))
    return batches


def make_batch(examples: Sequence[Example], *, batch_size: int, pad_id: int,
               buckets: Sequence[int], answer_only: bool = False) -> dict[str, np.ndarray]:
    """Padded arrays of up to `batch_size` examples (missing rows are empty)."""
    if len(examples) > batch_size:
        raise ValueError(f"{len(examples)} examples for a batch of {batch_size}")
    length = bucket_length(max(len(e) for e in examples), buckets)
    ids = np.full((batch_size, length), pad_id, np.int32)
    mask = np.zeros((batch_size, length), bool)
    loss = np.zeros((batch_size, length), np.float32)
    for row, e in enumerate(examples):
        n = len(e)
        ids[row, :n] = e.ids
        mask[row, :n] = True
        loss[row, max(1, e.answer_start if answer_only else 1):n] = 1.0
    return {"input_ids": ids, "attention_mask": mask, "loss_mask": loss}


def batch_at(examples: Sequence[Example], batch_index: int, *, epoch: int, batch_size: int,
             seed: int, pad_id: int, buckets: Sequence[int], answer_only: bool = False,
             sort_window: int = 16, shuffle: bool = True) -> dict[str, np.ndarray]:
    """Batch `batch_index` of epoch `epoch` (what a resumed run needs to pick up)."""
    plan = epoch_batches([len(e) for e in examples], batch_size=batch_size, seed=seed,
                         epoch=epoch, sort_window=sort_window, shuffle=shuffle)
    return make_batch([examples[int(i)] for i in plan[batch_index]], batch_size=batch_size,
                      pad_id=pad_id, buckets=buckets, answer_only=answer_only)
