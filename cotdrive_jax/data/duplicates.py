"""Recordings whose trajectories repeat another recording's: found and dropped.

Published scenario sets ship the same traffic more than once: 29 pairs of the
CommonRoad NGSIM US-101 files (`USA_US101-10_1_T-1` and `USA_US101-10_3_T-1`, ...) hold
identical trajectories under different file names, 47% of all rows. Kept, each copy is
its own recording, and a split puts one copy in train and the other in test.

A row's content key is (agent id, position on a `GRID_M` grid); frame numbers are left
out, so a copy whose frames are renumbered is caught too. A recording is a copy when at
least `CONTAINED` of its distinct keys are keys of one recording kept before it;
recordings are visited largest first (then by id), so the fuller copy is kept and a
cut-down one (a subset of it) is dropped. Keys are sampled (those whose hash is 0 mod
`SAMPLE`) for recordings of more than `SAMPLE_FROM` rows, so memory stays at a few bytes
per row; containment is estimated on the same sample for both sides.
"""

from __future__ import annotations

import logging

import numpy as np

from cotdrive_jax.data.splits import hash_ints
from cotdrive_jax.data.tracks import TrackTable

log = logging.getLogger(__name__)

GRID_M = 0.01  # positions are compared on a centimetre grid
CONTAINED = 0.9  # this share of a recording's keys found in one other: a copy
SAMPLE = 16  # keep 1 key in SAMPLE ...
SAMPLE_FROM = 200_000  # ... for recordings with more rows than this


def content_keys(agent: np.ndarray, x: np.ndarray, y: np.ndarray, *,
                 sample: bool) -> np.ndarray:
    """Distinct uint64 keys of (agent, x, y on the grid); every SAMPLE-th by hash."""
    h = hash_ints(agent, *(np.round(np.asarray(v, np.float64) / GRID_M) for v in (x, y)))
    if sample:
        h = h[h % np.uint64(SAMPLE) == 0]
    return np.unique(h)


class ContentKeys:
    """Content keys per recording, gathered one table at a time (prepare reads data
    larger than memory a file at a time); `find()` compares them. A recording of more
    than SAMPLE_FROM rows keeps only the sampled keys; once one has, every recording is
    compared on the sample, as if all had been sampled from the start."""

    def __init__(self):
        self.keys: dict[int, np.ndarray] = {}
        self.rows: dict[int, int] = {}
        self.sampled = False

    def add(self, table: TrackTable) -> None:
        rec = table["recording"]
        if len(rec) == 0:
            return
        starts = np.flatnonzero(np.r_[True, rec[1:] != rec[:-1]])
        if len(np.unique(rec[starts])) != len(starts):  # not grouped by recording
            table = table.sorted()
            rec = table["recording"]
            starts = np.flatnonzero(np.r_[True, rec[1:] != rec[:-1]])
        ends = np.r_[starts[1:], len(rec)]
        for s, e in zip(starts, ends, strict=True):
            r = int(rec[s])
            if r in self.keys:
                raise ValueError(f"recording {r} appears in two tables")
            big = e - s > SAMPLE_FROM
            self.sampled |= big
            self.keys[r] = content_keys(table["agent"][s:e], table["x"][s:e],
                                        table["y"][s:e], sample=big)
            self.rows[r] = int(e - s)

    def find(self) -> list[dict]:
        """[{"dropped": rec, "copy_of": rec, "contained": share}] for each copy found."""
        keys = self.keys
        if self.sampled:
            keys = {r: k[k % np.uint64(SAMPLE) == 0] for r, k in keys.items()}
        order = sorted(keys, key=lambda r: (-self.rows[r], r))
        kept: list[int] = []
        out = []
        for r in order:
            best, share = None, 0.0
            for k in kept:
                if len(keys[r]):
                    c = float(np.isin(keys[r], keys[k], assume_unique=True).mean())
                    if c > share:
                        best, share = k, c
            if best is not None and share >= CONTAINED:
                out.append({"dropped": r, "copy_of": best, "contained": round(share, 4)})
            else:
                kept.append(r)
        return sorted(out, key=lambda d: d["dropped"])


def drop_recordings(table: TrackTable, recordings) -> TrackTable:
    """The table without `recordings` (meta keeps its per-recording maps whole)."""
    if not len(recordings):
        return table
    return table.take(~np.isin(table["recording"], np.asarray(list(recordings))))


def describe(names: dict, rows: dict, found: list[dict]) -> list[dict]:
    """`found` with recording names (a reader's `meta["recording_names"]`) and row
    counts ({recording: rows}), for meta.json and the log."""
    def name(r):
        return str(names.get(r, names.get(str(r), r)))
    return [{"dropped": name(d["dropped"]), "copy_of": name(d["copy_of"]),
             "contained": d["contained"], "rows": int(rows.get(d["dropped"], 0))}
            for d in found]
