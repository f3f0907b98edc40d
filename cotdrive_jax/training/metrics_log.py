"""metrics.jsonl (one fsynced JSON line per row) and TensorBoard event files of a run.

    mlog = MetricsLog(workdir, resume_step=None)      # a fresh run: an empty file
    mlog = MetricsLog(workdir, resume_step=120)       # resumed: the rows up to step 120
    mlog.write({"step": 121, "split": "train", "loss": 0.31})
    rows = MetricsLog.read(workdir / "metrics.jsonl")

A resumed run keeps the rows up to the restored step and writes the rest again, so the
file reads as if the run had never stopped (no step twice). A line torn by a kill (the
last one) is dropped. `check(row) -> [bad field, ...]` (optional) vets every kept row
first: a row this run's stack did not write is a ValueError naming the file and line, and
nothing is cut from the file.

Every row has "step" and a split ("train", "val", "error") under `split_key`; its other
finite numbers go to TensorBoard (tensorboardX, optional) as "<split>/<field>" under
workdir/tb, purged past the restored step on resume.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cotdrive_jax.io_utils import atomic_path

log = logging.getLogger(__name__)

METRICS_JSONL = "metrics.jsonl"


def _num(o):
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o))


def read_numbered(path: str | Path, *, strict: bool = False) -> list[tuple[int, dict]]:
    """(line number, row) of every row. Undecodable lines are dropped (a kill tears only
    the last one); `strict`: one before the last is a ValueError naming the line."""
    path = Path(path)
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    rows = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rows.append((n, json.loads(line)))
        except json.JSONDecodeError as e:
            if strict and n < len(lines):
                raise ValueError(f"{path}:{n}: not a JSON record ({e.msg}) and not the last "
                                 f"line; the file is damaged") from e
    return rows


class MetricsLog:
    """metrics.jsonl + TensorBoard of one run (module docstring). `enabled` False (every
    process but the lead) writes nothing."""

    def __init__(self, workdir: str | Path, *, resume_step: int | None, enabled: bool = True,
                 split_key: str = "split", check: Callable[[dict], list] | None = None,
                 owner: str = "this run"):
        self.path = Path(workdir) / METRICS_JSONL
        self.split_key = split_key
        self.enabled = enabled
        self.writer = None
        if not enabled:
            return
        kept = []
        if resume_step is not None:  # keep the rows up to the restored step
            numbered = read_numbered(self.path, strict=check is not None)
            for line, row in numbered:
                bad = check(row) if check is not None else []
                if bad:
                    raise ValueError(f"{self.path}:{line}: not a metrics record of {owner} "
                                     f"(field {', '.join(repr(k) for k in bad)} missing or "
                                     f"wrong); move the file away to start its curve afresh")
            kept = [r for _, r in numbered if r.get("step", 0) <= resume_step]
        with atomic_path(self.path) as tmp:
            tmp.write_text("".join(json.dumps(r, sort_keys=True, default=_num) + "\n"
                                   for r in kept))
        try:
            from tensorboardX import SummaryWriter  # optional: metrics.jsonl has everything
        except ImportError:
            log.warning("tensorboardX is not installed: no TensorBoard event files")
        else:
            purge = None if resume_step is None else resume_step + 1
            self.writer = SummaryWriter(str(Path(workdir) / "tb"), purge_step=purge)

    @staticmethod
    def read(path: str | Path) -> list[dict]:
        """The rows of a metrics.jsonl (a torn line dropped)."""
        return [row for _, row in read_numbered(path)]

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps(row, sort_keys=True, default=_num) + "\n")
            f.flush()
            os.fsync(f.fileno())
        if self.writer is not None:
            split = row.get(self.split_key, "train")
            for k, v in row.items():
                if k in ("step", "epoch", self.split_key) or not isinstance(v, int | float):
                    continue
                if math.isfinite(v):
                    self.writer.add_scalar(f"{split}/{k}", v, row["step"])
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
