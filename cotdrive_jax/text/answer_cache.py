"""On-disk, append-only cache of teacher answers, keyed by a hash of the prompt.

A teacher run over tens of thousands of scenes takes hours and costs money; it gets
interrupted. Every answer is therefore appended to a JSONL file the moment it arrives
(written in one `os.write` on an O_APPEND descriptor, then fsync'ed), so a killed run
loses at most the answers still in flight, and a rerun asks only for what is missing.

One line per answer: `{"key", "model", "messages_hash", "answer", "created"}`.
`key` hashes everything that decides the answer (model, sampling settings, the whole
conversation); `messages_hash` hashes the conversation alone, so the same prompt can be
found across models. A kill in the middle of a write leaves a torn last line: on load it
is dropped with a warning and the file is cut back to its last complete line, so the
next append starts on a clean line and nothing after it is lost. A garbled line
anywhere else means the file is not (only) ours: that is an error naming file and line,
never a silent truncation. One process writes a file at a time (an flock on it says so
to a second process, which is refused); threads of that process share one instance,
which `open_cache` hands out per path.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import threading
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

RECORD_FIELDS = ("key", "model", "messages_hash", "answer", "created")


class CacheError(ValueError):
    """The cache file holds something that is not a cache record."""


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no spaces: equal values give equal bytes (and hashes)."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def sha256_hex(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def messages_hash(messages: Sequence[Mapping[str, Any]]) -> str:
    """Hash of the conversation alone (role and content of each message, in order)."""
    return sha256_hex(canonical_json([dict(m) for m in messages]))


def answer_key(*, model: str, temperature: float, max_tokens: int,
               messages: Sequence[Mapping[str, Any]],
               extra: Mapping[str, Any] | None = None) -> str:
    """The cache key: everything the endpoint's answer depends on, hashed. `extra`: other
    request fields (e.g. a grammar); left out of the key when empty, so keys made before
    it existed still match."""
    payload = {"model": model, "temperature": float(temperature),
               "max_tokens": int(max_tokens), "messages": [dict(m) for m in messages]}
    if extra:
        payload["extra"] = dict(extra)
    return sha256_hex(canonical_json(payload))


def _parse_record(line: bytes, *, path: Path, lineno: int) -> dict[str, Any]:
    try:
        record = json.loads(line)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CacheError(f"{path}: line {lineno} is not JSON ({exc})") from exc
    if not isinstance(record, dict):
        raise CacheError(f"{path}: line {lineno} is not a JSON object")
    missing = [f for f in RECORD_FIELDS if f not in record]
    if missing:
        raise CacheError(f"{path}: line {lineno} lacks field(s) {missing}")
    if not isinstance(record["key"], str) or not isinstance(record["answer"], str):
        raise CacheError(f"{path}: line {lineno}: 'key' and 'answer' must be strings")
    return record


class AnswerCache:
    """Thread-safe append-only answer cache backed by one JSONL file.

    `get(key)` returns the latest answer stored under `key` (or None); `put(...)` appends
    one record durably. Threads share one instance (see `open_cache`); a second process
    opening the same file while this one holds it gets a CacheError, because two writers
    could interleave a torn line with a whole one and lose both.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._answers: dict[str, str] = {}
        self.repaired_bytes = 0  # how many torn bytes the load cut off (0: none)
        self._fd = -1
        if self.path.is_dir():
            raise CacheError(f"{self.path} is a directory, not an answer cache file")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        try:
            # Lock before reading, so the repair below never races another writer.
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise CacheError(f"{self.path} is in use by another writer (a running teacher "
                             f"job?); wait for it or use another cache file") from None
        try:
            self._load()
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd

    # -- loading ---------------------------------------------------------------------------
    def _load(self) -> None:
        data = self.path.read_bytes()
        lines = data.split(b"\n")
        tail = lines.pop()  # b"" when the file ends with a newline, as every full write does
        for lineno, line in enumerate(lines, start=1):
            if line.strip():
                self._keep(_parse_record(line, path=self.path, lineno=lineno))
        if tail:
            self._repair_tail(tail, good_end=len(data) - len(tail), lineno=len(lines) + 1)

    def _repair_tail(self, tail: bytes, *, good_end: int, lineno: int) -> None:
        """A last line without its newline was cut by a kill mid-write (or just before the
        newline): keep it if it is a whole record, else drop it and truncate the file."""
        try:
            record = _parse_record(tail, path=self.path, lineno=lineno)
        except CacheError as exc:
            warnings.warn(f"{self.path}: dropping torn last line {lineno} "
                          f"({len(tail)} bytes; an interrupted write): {exc}", stacklevel=3)
            with open(self.path, "r+b") as f:
                f.truncate(good_end)
                f.flush()
                os.fsync(f.fileno())
            self.repaired_bytes = len(tail)
            return
        self._keep(record)
        with open(self.path, "ab") as f:  # finish the line so the next append starts clean
            f.write(b"\n")
            f.flush()
            os.fsync(f.fileno())

    def _keep(self, record: Mapping[str, Any]) -> None:
        self._answers[record["key"]] = record["answer"]

    # -- use -------------------------------------------------------------------------------
    def __len__(self) -> int:
        with self._lock:
            return len(self._answers)

    def __contains__(self, key: object) -> bool:
        with self._lock:
            return key in self._answers

    def get(self, key: str) -> str | None:
        with self._lock:
            return self._answers.get(key)

    def put(self, key: str, *, model: str, messages_hash: str, answer: str) -> None:
        """Append one answer and make it durable before returning."""
        record = {"key": key, "model": model, "messages_hash": messages_hash,
                  "answer": answer, "created": round(time.time(), 3)}
        line = (canonical_json(record) + "\n").encode("utf-8")
        with self._lock:
            if self._fd < 0:
                raise CacheError(f"{self.path}: cache is closed")
            view = memoryview(line)
            while view:  # os.write may write less than asked (signals, full disks)
                written = os.write(self._fd, view)
                view = view[written:]
            os.fsync(self._fd)
            self._answers[key] = answer

    def close(self) -> None:
        """Release the file (and its lock); `open_cache` then opens it afresh."""
        with self._lock:
            if self._fd >= 0:
                os.close(self._fd)
                self._fd = -1
        with _OPEN_LOCK:
            if _OPEN.get(self.path.resolve()) is self:
                del _OPEN[self.path.resolve()]

    @property
    def closed(self) -> bool:
        return self._fd < 0

    def __enter__(self) -> AnswerCache:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # a forgotten cache must not leak its descriptor
        fd = getattr(self, "_fd", -1)
        if fd >= 0:
            os.close(fd)


_OPEN: dict[Path, AnswerCache] = {}
_OPEN_LOCK = threading.Lock()


def open_cache(path: str | os.PathLike) -> AnswerCache:
    """The process's one open AnswerCache for `path` (opened on first use), so that several
    backends given the same cache file share its lock, its index and its writes."""
    resolved = Path(path).resolve()
    with _OPEN_LOCK:
        cache = _OPEN.get(resolved)
        if cache is None or cache.closed:
            cache = _OPEN[resolved] = AnswerCache(resolved)
        return cache


def read_cache_records(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Every complete record of a cache file, in file order (a torn last line is skipped,
    the file is not touched): for inspection and tests."""
    path = Path(path)
    lines = path.read_bytes().split(b"\n")
    tail = lines.pop()
    records = [_parse_record(line, path=path, lineno=i)
               for i, line in enumerate(lines, start=1) if line.strip()]
    if tail:
        try:
            records.append(_parse_record(tail, path=path, lineno=len(lines) + 1))
        except CacheError:
            pass
    return records
