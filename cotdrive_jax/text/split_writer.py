"""The resumable writer of a text dataset's splits, shared by text.build_dataset (teacher
annotations) and lm.annotate (student annotations).

    OUT/build.json              the request a build was started with (`prepare_out`)
    OUT/{split}.jsonl.partial   records appended chunk by chunk, fsynced per chunk
    OUT/{split}.failed.jsonl    windows whose answers never parsed (id, index, error, ...)
    OUT/{split}.jsonl           the records in window order, once the split is complete

A rerun annotates only the windows not yet in the partial file (a torn last line from a
kill is dropped; a damaged earlier line is an error, never silently lost). Failures are
appended before their chunk's records. With `failures_are_records` (lm.annotate keeps an
unparsed answer as a record) only the partial file says what is done, and a failure
logged just before a kill whose record never landed is dropped and logged again;
otherwise a failed window is done too and gets no record.
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cotdrive_jax.io_utils import atomic_path, check_replaceable, mark_output, write_json
from cotdrive_jax.text.jsonl import (
    JsonlAppender,
    count_lines,
    cut_torn_tail,
    iter_jsonl,
    read_jsonl,
    repair_tail,
    write_jsonl,
)

log = logging.getLogger(__name__)

BUILD_FILE = "build.json"  # the arguments a partial build was started with
FEATURES_DIR = "features"  # text.features' content-hash cache beside the annotations

# (window indices of one chunk) -> (its records, its failures); each has an "index".
AnnotateChunk = Callable[[np.ndarray], tuple[list[dict], list[dict]]]


def prepare_out(out: Path, request: dict, force: bool, keep: set[str]) -> None:
    """Check that OUT's partial build was started with the same request, or start over.

    `keep` names entries that survive a restart: the marker, the feature cache (keyed by
    annotation content, so still valid; only its per-split tables are stale) and an
    answer cache the user put inside OUT.
    """
    check_replaceable(out)
    build = out / BUILD_FILE
    if build.exists():
        previous = json.loads(build.read_text())
        if previous == request:
            return
        if not force:
            changed = sorted(k for k in set(previous) | set(request)
                             if previous.get(k) != request.get(k))
            raise SystemExit(f"{out} holds a build with other arguments ({', '.join(changed)} "
                             f"differ); pass --force to start over or choose another --out")
    if out.exists() and any(p.name not in keep for p in out.iterdir()):
        if not force and not build.exists():
            raise SystemExit(f"{out} is an output of another kind; pass --force to replace it")
        for p in out.iterdir():
            if p.name not in keep:
                shutil.rmtree(p) if p.is_dir() else p.unlink()
        for stale in [*out.glob(f"{FEATURES_DIR}/*/*.npy"),
                      *out.glob(f"{FEATURES_DIR}/*/features.json")]:
            stale.unlink()
    mark_output(out)
    write_json(build, request)


@dataclass(frozen=True)
class SplitCounts:
    records: int  # records in OUT/{split}.jsonl
    failed: int  # entries in OUT/{split}.failed.jsonl
    annotated: int  # windows annotated by this call (0 for a finished split)


class SplitWriter:
    """One split of OUT: `finished()` or `write(wanted, annotate_chunk, ...)`.

    `name` (default the split) names the files, e.g. "train.1-of-4" for one shard of a
    sharded build (text.build_dataset --shard). Memory does not grow with the split's
    records: the partial file is read back streaming, and written out in window order
    line by line (records are appended in ascending window order).
    """

    def __init__(self, out: Path, split: str, *, failures_are_records: bool = False,
                 name: str | None = None):
        self.split = split
        name = name or split
        self.final = out / f"{name}.jsonl"
        self.partial = out / f"{name}.jsonl.partial"
        self.failed = out / f"{name}.failed.jsonl"
        self.failures_are_records = failures_are_records

    def finished(self) -> SplitCounts | None:
        """The counts of a split already complete, else None."""
        if not self.final.exists():
            return None
        failed = count_lines(self.failed) if self.failed.exists() else 0
        return SplitCounts(count_lines(self.final), failed, 0)

    def _done(self) -> np.ndarray:
        """Window indices already done (recorded, or failed where failures are no records)."""
        cut_torn_tail(self.partial)
        done = (np.fromiter((r["index"] for _, r, _ in iter_jsonl(self.partial)), np.int64)
                if self.partial.exists() else np.zeros(0, np.int64))
        failures = repair_tail(self.failed)  # few: kept in memory
        fail_idx = np.array([r["index"] for r in failures], np.int64)
        if not self.failures_are_records:
            return np.union1d(done, fail_idx)
        keep = [r for r, ok in zip(failures, np.isin(fail_idx, done), strict=True) if ok]
        if len(keep) != len(failures):  # logged just before a kill; its record never landed
            write_jsonl(self.failed, keep)
        return np.unique(done)

    def _write_final(self) -> int:
        """Copy the partial file to the final one in window order; returns its records."""
        n, last = 0, -1
        with atomic_path(self.final) as tmp, tmp.open("wb") as f:
            for _, rec, line in iter_jsonl(self.partial, raw=True):
                if rec["index"] <= last:
                    break
                last = rec["index"]
                f.write(line if line.endswith(b"\n") else line + b"\n")
                n += 1
            else:
                return n
        # Not in ascending order (appended by something else): sort in memory, as before.
        log.warning("%s: records not in window order; sorting them in memory", self.partial)
        records = sorted(read_jsonl(self.partial), key=lambda r: r["index"])
        write_jsonl(self.final, records)
        return len(records)

    def write(self, wanted: Sequence[int], annotate_chunk: AnnotateChunk, *, chunk: int,
              desc: str, progress: bool = True, all_failed_is_error: bool = False
              ) -> SplitCounts:
        """Annotate the `wanted` windows not yet done, `chunk` at a time (one durable
        append each), then write the split in window order and remove the partial file."""
        wanted = np.asarray(wanted, np.int64).reshape(-1)
        todo = wanted[~np.isin(wanted, self._done())]
        bar = tqdm(total=len(wanted), initial=len(wanted) - len(todo), unit="scene",
                   desc=desc, disable=not progress)
        with JsonlAppender(self.partial) as sink, JsonlAppender(self.failed) as failures:
            for start in range(0, len(todo), chunk):
                idx = todo[start:start + chunk]
                records, fails = annotate_chunk(idx)
                failures.write(fails)  # before the records: a kill in between re-logs it
                sink.write(records)
                bar.update(len(idx))
        bar.close()
        failed = repair_tail(self.failed)
        n_records = count_lines(self.partial)
        expected = len(wanted) - (0 if self.failures_are_records else len(failed))
        if n_records != expected:
            raise RuntimeError(f"{self.partial}: {n_records} records and {len(failed)} "
                               f"failures for {len(wanted)} windows")
        if failed:
            log.warning("%s: %d of %d windows' answers did not parse; listed in %s",
                        self.split, len(failed), len(wanted), self.failed)
            if all_failed_is_error and not n_records:
                raise RuntimeError(f"every {self.split} window failed; first: "
                                   f"{failed[0]['error']}")
        else:
            self.failed.unlink(missing_ok=True)
        n_records = self._write_final()
        self.partial.unlink()
        return SplitCounts(n_records, len(failed), len(todo))
