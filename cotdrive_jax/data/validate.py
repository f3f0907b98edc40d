"""Shared bad-input checks used by every reader in `cotdrive_jax.data.readers`.

Policy (one place, so every source behaves the same):

* Problems that make a whole file unusable -- an empty file, no data rows, missing
  columns (which includes a header cut short), wrong units or time step for the file as
  a whole, a format the reader cannot parse -- always raise `TrackError`.
* Problems confined to rows -- NaN/inf or non-numeric values, a line with the wrong
  number of fields (a truncated last line), duplicate or backwards frames within a
  track, a vehicle id reused for a second vehicle, implausible values -- are collected
  by a `Problems` object. With `skip_bad_tracks=False` (the default) the earliest one
  raises a `TrackError` naming the file, the 1-based line of the source file (a header
  line counts) and the column. With `skip_bad_tracks=True` every (recording, agent)
  track that has a bad row is dropped whole, the rest is kept, a warning is logged and
  the table's meta says `skipped_tracks` (count) and `skipped_track_reasons` (short
  list of messages). Rows whose track cannot be identified (their id itself is bad)
  share the key `NO_TRACK` and count as one skipped track.

Text files are read by data/text_tables.py (`read_text_table`: rows with their source
lines, and the lines with a wrong number of fields, which `flag_bad_lines` reports).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from cotdrive_jax.data.text_tables import TextTable, read_text_table, sniff_first_line
from cotdrive_jax.data.tracks import TRACK_KEY_BASE, TrackError

# The readers reach the text-table reader through this module (`V.read_text_table`).
__all__ = ["NO_TRACK", "Problems", "TextTable", "as_float", "bad_line_keys", "check_frames",
           "consecutive_pairs", "flag_bad_lines", "lookup", "merge_reports", "nearest_choice",
           "numeric_columns", "ratio_ok", "read_text_table", "sniff_first_line", "speed_ratio",
           "track_key", "track_key_parts"]

log = logging.getLogger("cotdrive_jax.data.readers")

NO_TRACK = -1  # track key of rows whose own id is unreadable
_KEY_BASE = TRACK_KEY_BASE  # key = recording * base + agent, as TrackTable.track_keys
MAX_REASONS = 20  # reasons kept in meta["skipped_track_reasons"]
_NA_TEXT = ("nan", "", "na", "n/a", "null", "none", "-nan")  # read as missing (NaN)


def track_key(recording: np.ndarray, agent: np.ndarray) -> np.ndarray:
    """int64 key per row, `NO_TRACK` where the agent (or recording) id is not finite.

    The same key as `TrackTable.track_keys()` for finite ids; the one place readers make
    track keys from raw (maybe NaN) columns.
    """
    rec = np.asarray(recording, np.float64)
    ag = np.asarray(agent, np.float64)
    ok = np.isfinite(rec) & np.isfinite(ag)
    key = np.full(len(ag), NO_TRACK, np.int64)
    key[ok] = rec[ok].astype(np.int64) * _KEY_BASE + ag[ok].astype(np.int64)
    return key


def track_key_parts(key):
    """(recording, agent) of a `track_key` (scalar or array; agent ids below 2**40)."""
    key = np.asarray(key, np.int64)
    rec, agent = np.divmod(key, _KEY_BASE)
    return (int(rec), int(agent)) if key.ndim == 0 else (rec, agent)


# ------------------------------------------------------------------------- problems


@dataclasses.dataclass
class Issue:
    path: Path
    row_index: int | None  # index into the reader's rows (line looked up late)
    line: int | None  # explicit 1-based line (other file, or a dropped line)
    column: str | None
    message: str
    keys: np.ndarray  # affected track keys
    count: int  # offending rows


class Problems:
    """Row problems of one source file; see the module docstring for the policy.

    `lines[i]` is the 1-based source line of row i (or None while unknown: a reader may
    set `problems.lines` before `resolve`). `keys[i]` is row i's track key.
    """

    def __init__(self, path: str | Path, keys: np.ndarray, lines: np.ndarray | None):
        self.path = Path(path)
        self.keys = np.asarray(keys, np.int64)
        self.lines = lines
        self.issues: list[Issue] = []
        self.bad = np.zeros(len(self.keys), bool)

    def flag(self, mask: np.ndarray, column: str | None, message: str, *,
             detail: Callable[[int], str] | None = None, path: str | Path | None = None,
             lines: np.ndarray | None = None) -> int:
        """Flag rows `mask`; `detail(first_row)` adds specifics to the message.

        `path`/`lines` name another file's lines for these rows (e.g. a meta file).
        Returns the number of flagged rows.
        """
        mask = np.asarray(mask, bool)
        idx = np.flatnonzero(mask)
        if len(idx) == 0:
            return 0
        first = int(idx[0])
        if lines is not None:
            order = np.argsort(np.asarray(lines)[idx], kind="stable")
            first = int(idx[order[0]])
        msg = message if detail is None else f"{message} ({detail(first)})"
        if len(idx) > 1:
            msg += f"; {len(idx)} such rows"
        line = None if lines is None else int(np.asarray(lines)[first])
        self.issues.append(Issue(Path(path) if path is not None else self.path,
                                 None if lines is not None else first, line, column, msg,
                                 np.unique(self.keys[idx]), len(idx)))
        self.bad |= mask
        return len(idx)

    def flag_lines(self, lines: np.ndarray, keys: np.ndarray, column: str | None,
                   message: str, *, detail: Callable[[int], str] | None = None) -> None:
        """Flag lines that are not among the rows (dropped before parsing)."""
        lines = np.asarray(lines)
        if len(lines) == 0:
            return
        msg = message if detail is None else f"{message} ({detail(0)})"
        if len(lines) > 1:
            msg += f"; {len(lines)} such lines"
        self.issues.append(Issue(self.path, None, int(lines[0]), column, msg,
                                 np.unique(np.asarray(keys, np.int64)), len(lines)))

    def _line_of(self, issue: Issue) -> int | None:
        if issue.line is not None:
            return issue.line
        if issue.row_index is not None and self.lines is not None:
            return int(self.lines[issue.row_index])
        return None

    def _error(self, issue: Issue, suffix: str = "") -> TrackError:
        return TrackError(issue.message + suffix, path=issue.path, row=self._line_of(issue),
                          column=issue.column)

    def messages(self) -> list[str]:
        """Every problem as its error message (file, line, column), in flag order."""
        return [str(self._error(iss)) for iss in self.issues]

    def first_error(self) -> TrackError | None:
        if not self.issues:
            return None

        def order(item):
            i, iss = item
            ln = self._line_of(iss)
            return (iss.path != self.path, ln if ln is not None else math.inf, i)

        _, first = min(enumerate(self.issues), key=order)
        more = len(self.issues) - 1
        return self._error(first, f" [and {more} more problem(s)]" if more else "")

    def resolve(self, skip_bad_tracks: bool) -> tuple[np.ndarray, dict[str, Any]]:
        """Raise the earliest problem, or drop bad tracks; returns (keep mask, report)."""
        report = {"skipped_tracks": 0, "skipped_track_reasons": []}
        if not self.issues:
            return np.ones(len(self.keys), bool), report
        if not skip_bad_tracks:
            raise self.first_error()
        bad_keys = np.unique(np.concatenate([iss.keys for iss in self.issues]))
        keep = ~np.isin(self.keys, bad_keys) & ~self.bad
        reasons = self.messages()
        if not keep.any():
            raise TrackError(f"no usable tracks: all {len(bad_keys)} tracks have bad rows; "
                             f"first problem: {self.first_error()}", path=self.path)
        report = {"skipped_tracks": int(len(bad_keys)),
                  "skipped_track_reasons": _cap(reasons)}
        log.warning("%s: skipped %d bad track(s): %s", self.path, len(bad_keys),
                    "; ".join(reasons[:3]) + (" ..." if len(reasons) > 3 else ""))
        return keep, report


def _cap(reasons: list[str]) -> list[str]:
    if len(reasons) <= MAX_REASONS:
        return list(reasons)
    return list(reasons[:MAX_REASONS]) + [f"... and {len(reasons) - MAX_REASONS} more"]


def merge_reports(reports: Sequence[dict]) -> dict[str, Any]:
    """Sum the skip reports of several files."""
    reasons: list[str] = []
    for r in reports:
        reasons.extend(r.get("skipped_track_reasons", []))
    return {"skipped_tracks": int(sum(r.get("skipped_tracks", 0) for r in reports)),
            "skipped_track_reasons": _cap(reasons)}


# --------------------------------------------------------------------------- checks


def numeric_columns(problems: Problems, frame: pd.DataFrame, columns: Sequence[str], *,
                    integer: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """float64 arrays of `columns`, flagging non-numeric, NaN, inf and non-integers."""
    out = {}
    for c in columns:
        s = frame[c]
        text_rows = np.zeros(len(s), bool)
        if pd.api.types.is_numeric_dtype(s) and not pd.api.types.is_bool_dtype(s):
            v = s.to_numpy(np.float64, na_value=np.nan)
        else:
            v = pd.to_numeric(s, errors="coerce").to_numpy(np.float64, na_value=np.nan)
            na_text = s.astype(str).str.strip().str.lower().isin(_NA_TEXT).to_numpy()
            text_rows = ~s.isna().to_numpy() & np.isnan(v) & ~na_text
            problems.flag(text_rows, c, "not a number",
                          detail=lambda i, s=s: f"got {str(s.iloc[i])!r}")
        problems.flag(np.isnan(v) & ~text_rows, c, "missing value (NaN)")
        problems.flag(np.isinf(v), c, "infinite value", detail=lambda i, v=v: f"got {v[i]}")
        if c in integer:
            fin = np.isfinite(v)
            nonint = fin & (v != np.round(v))
            problems.flag(nonint, c, "not an integer", detail=lambda i, v=v: f"got {v[i]}")
        out[c] = v
    return out


def check_frames(problems: Problems, keys: np.ndarray, frame: np.ndarray,
                 column: str, *, agent: np.ndarray | None = None) -> None:
    """Flag duplicate and backwards frames within each track, in file (row) order."""
    keys = np.asarray(keys, np.int64)
    frame = np.asarray(frame, np.float64)
    order = np.argsort(keys, kind="stable")
    k, f = keys[order], frame[order]
    same = (k[1:] == k[:-1]) & (k[1:] != NO_TRACK)
    d = f[1:] - f[:-1]
    later = order[1:]
    earlier = order[:-1]
    prev_of = np.full(len(keys), -1, np.int64)
    prev_of[later] = earlier

    def detail(i: int) -> str:
        who = f" of agent {agent[i]:g}" if agent is not None else ""
        p = prev_of[i]
        if p >= 0 and problems.lines is not None:
            return (f"frame {frame[i]:g}{who} after frame {frame[p]:g} on line "
                    f"{problems.lines[p]}")
        return f"frame {frame[i]:g}{who}"

    dup = np.zeros(len(keys), bool)
    dup[later[same & (d == 0)]] = True
    back = np.zeros(len(keys), bool)
    back[later[same & (d < 0)]] = True
    problems.flag(dup, column, "duplicate frame within a track", detail=detail)
    problems.flag(back, column, "frames not increasing within a track",
                  detail=detail)


def consecutive_pairs(keys: np.ndarray, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) of successive rows of one track (rows sorted by key, frame)."""
    keys = np.asarray(keys)
    i = np.flatnonzero((keys[1:] == keys[:-1]) & (keys[1:] != NO_TRACK))
    j = i + 1
    ok = np.asarray(frame)[j] > np.asarray(frame)[i]
    return i[ok], j[ok]


def speed_ratio(keys: np.ndarray, frame: np.ndarray, x: np.ndarray, y: np.ndarray,
                speed: np.ndarray, frame_rate: float, *, min_speed: float) -> tuple[float, int]:
    """Median of (speed from position differences) / (stored speed) over moving pairs.

    Rows must be sorted by (key, frame). Returns (nan, 0) without usable pairs. A ratio
    of 1 means positions, stored speeds and the frame rate agree; a wrong frame rate r'
    for a true rate r gives r'/r; positions in metres read as feet give 0.3048.
    """
    i, j = consecutive_pairs(keys, frame)
    if len(i) == 0:
        return math.nan, 0
    dt = (np.asarray(frame, np.float64)[j] - np.asarray(frame, np.float64)[i]) / frame_rate
    dist = np.hypot(x[j] - x[i], y[j] - y[i])
    v = 0.5 * (np.abs(speed[i]) + np.abs(speed[j]))
    use = (v > min_speed) & np.isfinite(dist) & np.isfinite(v) & (dt > 0)
    if not use.any():
        return math.nan, 0
    return float(np.median(dist[use] / dt[use] / v[use])), int(use.sum())


def nearest_choice(value: float, choices: Sequence[float]) -> float:
    """The choice nearest to `value` on a log scale."""
    c = np.asarray(choices, np.float64)
    return float(c[np.argmin(np.abs(np.log(c) - math.log(max(value, 1e-12))))])


def lookup(sorted_ids: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(found, position) of each (float, maybe NaN) query id in sorted int ids."""
    q = np.asarray(query, np.float64)
    fin = np.isfinite(q)
    qi = np.where(fin, q, -(1 << 62)).astype(np.int64)
    if len(sorted_ids) == 0:
        return np.zeros(len(q), bool), np.zeros(len(q), np.int64)
    pos = np.minimum(np.searchsorted(sorted_ids, qi), len(sorted_ids) - 1)
    return fin & (sorted_ids[pos] == qi), pos


def as_float(series: pd.Series) -> np.ndarray:
    """float64 values, NaN where not numeric (no flagging)."""
    return pd.to_numeric(series, errors="coerce").to_numpy(np.float64, na_value=np.nan)


def bad_line_keys(tt: TextTable, recording, id_column: str) -> np.ndarray:
    """Track keys of the wrong-field-count lines (NO_TRACK where the id is unreadable)."""
    n = len(tt.bad_lines)
    ids = as_float(tt.bad[id_column]) if id_column in tt.bad else np.full(n, np.nan)
    ids = np.where(ids == np.round(ids), ids, np.nan)
    return track_key(np.broadcast_to(np.asarray(recording, np.float64), (n,)), ids)


def flag_bad_lines(problems: Problems, tt: TextTable, keys: np.ndarray) -> None:
    """Flag the lines of `tt` that had the wrong number of fields."""
    if len(tt.bad_lines) == 0:
        return
    nf = tt.bad_nfields
    m = len(tt.names)
    column = tt.names[min(int(nf[0]), m - 1)]
    problems.flag_lines(tt.bad_lines, keys, column,
                        "wrong number of fields (truncated or malformed line)",
                        detail=lambda i: f"line has {nf[i]} fields, expected {m}")


RATIO_OK = (0.8, 1.25)


def ratio_ok(ratio: float) -> bool:
    return not math.isfinite(ratio) or RATIO_OK[0] <= ratio <= RATIO_OK[1]
