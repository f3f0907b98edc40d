"""Atomic file and directory writes: a crash never leaves a complete-looking output."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside `path`; rename it onto `path` only on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; outputs get the usual mode
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


# Written into every directory atomic_dir makes: only such a directory (or an empty one)
# is ever replaced, so `--out` pointed at a folder of the user's own never wipes it.
OUTPUT_MARKER = ".cotdrive-output"


def mark_output(path: str | os.PathLike) -> None:
    """Create directory `path` (if needed) and mark it as this package's output."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    (path / OUTPUT_MARKER).write_text("written by cotdrive_jax; safe to replace\n")


def check_replaceable(path: str | os.PathLike) -> None:
    """Raise unless `path` is absent, empty, or an output this package wrote."""
    path = Path(path)
    if not path.exists():
        return
    if not path.is_dir():
        raise FileExistsError(f"{path} exists and is not a directory; choose another output")
    if (path / OUTPUT_MARKER).exists() or not any(path.iterdir()):
        return
    names = sorted(p.name for p in path.iterdir())[:5]
    raise FileExistsError(f"{path} holds files this package did not write ({names}); "
                          f"refusing to replace it: remove it or choose another output")


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, *, overwrite: bool = True):
    """Yield a temporary directory beside `path`; swap it into place only on success.

    An existing `path` is replaced only if it is empty or was written by atomic_dir
    (it holds OUTPUT_MARKER): never a directory of someone else's files.
    """
    path = Path(path).resolve()  # "." has no name to put a sibling temp dir beside
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists")
    check_replaceable(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        mark_output(tmp)
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700
        if path.exists():
            check_replaceable(path)  # again: it may have changed while we worked
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def write_json(path: str | os.PathLike, obj: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=_jsonable) + "\n")


def _jsonable(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")
