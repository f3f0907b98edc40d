"""Track tables held for a second pass, in memory while small and on disk past a limit.

prepare reads its input once, one file at a time: the first pass gathers what needs the
whole dataset (duplicates, the split plan), the second cuts windows. Tables are kept in
memory until they hold `memory_rows` rows together; from then on every table (those held
included) is written to DIR/<n>/<column>.npy and read back memory-mapped, so a dataset of
any size costs one file's rows of memory, not the whole table.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cotdrive_jax.data.tracks import TrackTable

log = logging.getLogger(__name__)

MEMORY_ROWS = 4_000_000  # ~0.5 GB of track columns; past this the tables go to disk


class TrackSpill:
    """Append tables with `add`; iterate them back in order (any number of times)."""

    def __init__(self, root: str | Path, *, memory_rows: int = MEMORY_ROWS):
        self.root = Path(root)
        self.memory_rows = memory_rows
        self._held_rows = 0
        self._entries: list[tuple[Path, dict] | TrackTable] = []
        self._written = 0
        self.spilled = False

    def add(self, table: TrackTable) -> None:
        if self.spilled:
            self._entries.append(self._write(table))
            return
        self._entries.append(table)
        self._held_rows += len(table)
        if self._held_rows > self.memory_rows:
            log.info("track tables past %d rows: kept on disk in %s from here on",
                     self.memory_rows, self.root)
            self.spilled = True
            self._entries = [self._write(t) if isinstance(t, TrackTable) else t
                             for t in self._entries]

    def __iter__(self) -> Iterator[TrackTable]:
        for entry in self._entries:
            if isinstance(entry, TrackTable):
                yield entry
            else:
                folder, meta = entry
                cols = {p.stem: np.load(p, mmap_mode="r") for p in sorted(folder.glob("*.npy"))}
                yield TrackTable(cols, meta)

    def close(self) -> None:
        """Delete what was written to disk."""
        self._entries = []
        shutil.rmtree(self.root, ignore_errors=True)

    def _write(self, table: TrackTable) -> tuple[Path, dict]:
        folder = self.root / f"{self._written:06d}"
        self._written += 1
        folder.mkdir(parents=True)
        for name, col in table.columns.items():
            np.save(folder / f"{name}.npy", np.ascontiguousarray(col))
        return folder, table.meta
