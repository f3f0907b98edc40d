"""JSON Lines files that survive a kill: strict reads, durable appends, torn-tail repair."""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

from cotdrive_jax.io_utils import atomic_path

log = logging.getLogger(__name__)


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """Every record of a finished file; a bad line is an error naming file and line."""
    return [rec for _, rec, _ in iter_jsonl(path)]


def iter_jsonl(path: str | os.PathLike, *, raw: bool = False
               ) -> Iterator[tuple[int, dict, bytes]]:
    """(line number, record, line bytes) of each record, one line in memory at a time;
    a bad line is an error naming file and line, as in read_jsonl. `raw`: the line's
    bytes are the third item (else b"")."""
    path = Path(path)
    with path.open("rb") as f:
        for line_no, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{line_no}: not a JSON record ({e.msg})") from e
            if not isinstance(rec, dict):
                raise ValueError(f"{path}:{line_no}: expected a JSON object")
            yield line_no, rec, (line if raw else b"")


def count_lines(path: str | os.PathLike) -> int:
    """Non-blank lines of a file (records of a finished JSONL file), streaming."""
    with Path(path).open("rb") as f:
        return sum(1 for line in f if line.strip())


def cut_torn_tail(path: str | os.PathLike) -> None:
    """Cut a torn last line (a kill mid-append) off a file, reading only its tail."""
    path = Path(path)
    if not path.exists():
        return
    size = path.stat().st_size
    with path.open("r+b") as f:
        end = size
        while end > 0:  # find the last newline, reading backwards in blocks
            start = max(0, end - 65_536)
            f.seek(start)
            block = f.read(end - start)
            k = block.rfind(b"\n")
            if k >= 0:
                good_end = start + k + 1
                break
            end = start
        else:
            good_end = 0
        if good_end < size:
            log.warning("%s: dropping a torn last line (%d bytes) left by an interrupted run",
                        path, size - good_end)
            f.truncate(good_end)


def repair_tail(path: str | os.PathLike) -> list[dict]:
    """Records of a file being appended to; a torn last line (a kill mid-write) is cut off.

    Only the final line may be torn: appends are whole lines, so a bad line before it
    means the file is damaged some other way, which is an error, not something to drop.
    """
    path = Path(path)
    if not path.exists():
        return []
    data = path.read_bytes()
    # Appends are whole lines ending in "\n": anything after the last newline is torn.
    good_end = data.rfind(b"\n") + 1
    records = []
    for line_no, raw in enumerate(data[:good_end].splitlines(), 1):
        if not raw.strip():
            continue
        try:
            records.append(json.loads(raw))
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}:{line_no}: not a JSON record ({e.msg}) and not the "
                             f"last line; the file is damaged") from e
    if good_end < len(data):
        log.warning("%s: dropping a torn last line (%d bytes) left by an interrupted run",
                    path, len(data) - good_end)
        with path.open("r+b") as f:
            f.truncate(good_end)
    return records


class JsonlAppender:
    """Appends whole lines and fsyncs each batch, so a kill loses at most that batch."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = self.path.open("ab")

    def write(self, records: Iterable[dict]) -> None:
        blob = b"".join(json.dumps(r, ensure_ascii=False).encode() + b"\n"
                        for r in records)
        if blob:
            self._f.write(blob)
            self._f.flush()
            os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_jsonl(path: str | os.PathLike, records: Iterable[dict]) -> None:
    """Write a whole file atomically."""
    with atomic_path(path) as tmp, tmp.open("w", encoding="utf-8") as f:
        for r in records:
            f.write(json.dumps(r, ensure_ascii=False) + "\n")
