"""Text tables (CSV or whitespace-separated) read with the source line of every row.

    tt = read_text_table(path, whitespace=False, header=True, required=["id", "frame"])
    tt.frame        # the rows with the right field count (pandas)
    tt.lines        # their 1-based source lines (a header line counts)
    tt.bad, tt.bad_lines, tt.bad_nfields     # the lines with a wrong field count

The file is split into lines with numpy before pandas parses it, so a line with the
wrong number of fields is found with its line number instead of failing the whole parse
(or silently becoming a NaN row); data/validate.py turns those into row problems.
Whole-file problems (empty, no data rows, missing columns, every line wrong) raise
`TrackError`. Quoted fields containing separators or line breaks are not supported
(none of the supported formats uses them).
"""

from __future__ import annotations

import dataclasses
import io
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from cotdrive_jax.data.tracks import TrackError

log = logging.getLogger("cotdrive_jax.data.readers")

_CHUNK = 1 << 23  # bytes per numpy pass when counting fields
_WS = (32, 9, 13, 11, 12)  # space, tab, CR, VT, FF


@dataclasses.dataclass
class TextTable:
    """A parsed text table with the source line of each row.

    `frame` holds the rows with the right field count (as pandas parsed them),
    `lines[i]` the 1-based source line of row i. `bad` holds the lines with a wrong
    field count as strings (column names as far as the fields go), `bad_lines` their
    line numbers and `bad_nfields` their field counts.
    """

    path: Path
    frame: pd.DataFrame
    lines: np.ndarray
    names: list[str]
    header_line: int | None
    bad: pd.DataFrame
    bad_lines: np.ndarray
    bad_nfields: np.ndarray


def _line_spans(arr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    nl = np.flatnonzero(arr == 10)
    starts = np.r_[0, nl + 1]
    ends = np.r_[nl, len(arr)]
    if len(arr) and arr[-1] == 10:  # no line after the final newline
        starts, ends = starts[:-1], ends[:-1]
    return starts.astype(np.int64), ends.astype(np.int64)


def _field_counts(arr: np.ndarray, starts: np.ndarray, ends: np.ndarray,
                  whitespace: bool) -> tuple[np.ndarray, np.ndarray]:
    """(fields per line, non-blank per line), in chunks of whole lines."""
    n = len(starts)
    fields = np.zeros(n, np.int64)
    nonblank = np.zeros(n, bool)
    i = 0
    while i < n:
        j = int(np.searchsorted(starts, starts[i] + _CHUNK, side="left"))
        j = max(j, i + 1)
        a, b = int(starts[i]), int(ends[j - 1])
        sub = arr[a:b]
        s, e = starts[i:j] - a, ends[i:j] - a
        is_ws = np.isin(sub, _WS) | (sub == 10)
        cs_nonws = np.r_[0, np.cumsum(~is_ws, dtype=np.int64)]
        nonblank[i:j] = (cs_nonws[e] - cs_nonws[s]) > 0
        if whitespace:
            prev_ws = np.r_[True, is_ws[:-1]]
            tok = ~is_ws & prev_ws
            cs = np.r_[0, np.cumsum(tok, dtype=np.int64)]
            fields[i:j] = cs[e] - cs[s]
        else:
            cs = np.r_[0, np.cumsum(sub == 44, dtype=np.int64)]
            fields[i:j] = cs[e] - cs[s] + 1
        i = j
    return fields, nonblank


def _select_lines(arr: np.ndarray, starts: np.ndarray, ends: np.ndarray,
                  keep: np.ndarray) -> bytes:
    """The bytes of the kept lines, each ending in a newline (vectorised)."""
    if not keep.any():
        return b""
    # Line spans plus their newlines tile the file exactly; a last line without a
    # newline gets one appended.
    padded = arr if arr[-1] == 10 else np.r_[arr, np.uint8(10)]
    byte_keep = np.repeat(keep, ends - starts + 1)
    return padded[byte_keep].tobytes()


def _split_header(text: str, whitespace: bool) -> list[str]:
    text = text.lstrip("\ufeff").strip()
    parts = text.split() if whitespace else text.split(",")
    return [p.strip().strip('"').strip("'").strip() for p in parts]


def read_text_table(path: str | Path, *, whitespace: bool, header: bool,
                    names: Sequence[str] | None = None,
                    required: Sequence[str] = ()) -> TextTable:
    """Parse a CSV (comma) or whitespace-separated text file with line bookkeeping.

    With `header=True` the first non-blank line names the columns; `required` names are
    matched case-insensitively and renamed to the spelling given here. Without a header,
    `names` gives the columns and their count. Raises `TrackError` for an empty file, a
    file with no data rows, missing columns, and a file whose every data line has the
    wrong field count; other wrong-count lines come back in `bad*` for the reader.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise TrackError(f"cannot read file: {e}", path=path) from e
    arr = np.frombuffer(data, np.uint8)
    if len(arr) == 0:
        raise TrackError("empty file (no data)", path=path, row=1)
    starts, ends = _line_spans(arr)
    # Strip a trailing CR of CRLF files from the spans.
    if len(starts):
        cr = (ends > starts) & (arr[np.maximum(ends - 1, 0)] == 13)
        ends_nocr = ends - cr
    else:
        ends_nocr = ends
    fields, nonblank = _field_counts(arr, starts, ends_nocr, whitespace)
    content = np.flatnonzero(nonblank)
    if len(content) == 0:
        raise TrackError("empty file (no data)", path=path, row=1)
    if arr[-1] != 10:
        # A copy cut inside the last number still parses (2.56 -> 2.5); the only trace
        # is the missing final newline, which some writers omit too: warn, not fail.
        log.warning("%s: no newline at the end of the file; its last line (%d) may have "
                    "been cut short", path, int(content[-1]) + 1)

    header_line = None
    if header:
        h = int(content[0])
        header_line = h + 1
        col_names = _split_header(data[starts[h]:ends_nocr[h]].decode("utf-8", "replace"),
                                  whitespace)
        data_idx = content[1:]
    else:
        if names is None:
            raise ValueError("read_text_table needs names when header=False")
        col_names = list(names)
        data_idx = content
    expected = len(col_names)

    # Required columns (case-insensitive) and their canonical spelling.
    lower = {c.lower(): i for i, c in reversed(list(enumerate(col_names)))}
    missing = [r for r in required if r.lower() not in lower]
    if missing:
        raise TrackError(
            f"missing column(s) {missing}; the header has {col_names} (wrong file, or a "
            f"header cut short?)", path=path, row=header_line or 1, column=missing[0])
    for r in required:
        col_names[lower[r.lower()]] = r
    seen: dict[str, int] = {}
    for i, c in enumerate(col_names):  # unique names (pandas-style .1, .2 for repeats)
        k = seen.get(c, 0)
        seen[c] = k + 1
        if k:
            col_names[i] = f"{c}.{k}"

    if len(data_idx) == 0:
        raise TrackError("no data rows after the header", path=path,
                         row=(header_line or 0) + 1)
    good = fields[data_idx] == expected
    if not good.any():
        first = int(data_idx[0])
        raise TrackError(
            f"every data line has the wrong number of fields (line has {fields[first]}, "
            f"expected {expected}: {col_names}); wrong separator or format?",
            path=path, row=first + 1, column=col_names[min(fields[first], expected - 1)])

    good_idx = data_idx[good]
    bad_idx = data_idx[~good]
    sep = r"\s+" if whitespace else ","
    clean = (len(bad_idx) == 0 and len(content) == len(starts)
             and (not header or content[0] == 0))
    if clean:
        buf = data
    else:
        keep = np.zeros(len(starts), bool)
        keep[good_idx] = True
        if header:
            keep[content[0]] = True
        buf = _select_lines(arr, starts, ends, keep)
    try:
        frame = pd.read_csv(io.BytesIO(buf), sep=sep, header=0 if header else None,
                            names=None if header else col_names, engine="c",
                            skipinitialspace=not whitespace, low_memory=False)
    except (pd.errors.ParserError, UnicodeDecodeError, ValueError) as e:
        raise TrackError(f"cannot parse as {'whitespace' if whitespace else 'CSV'} table: "
                         f"{e}", path=path) from e
    if header:
        frame.columns = col_names
    if len(frame) != len(good_idx):
        raise TrackError(f"parsed {len(frame)} rows from {len(good_idx)} lines (quoted "
                         f"fields or stray line breaks are not supported)", path=path)

    if len(bad_idx):
        keep = np.zeros(len(starts), bool)
        keep[bad_idx] = True
        bad_buf = _select_lines(arr, starts, ends, keep)
        width = int(max(fields[bad_idx].max(), 1))
        bad = pd.read_csv(io.BytesIO(bad_buf), sep=sep, header=None,
                          names=list(range(width)), dtype=str, engine="c",
                          skipinitialspace=not whitespace, keep_default_na=False)
        bad = bad.iloc[:, :expected]
        bad.columns = col_names[:bad.shape[1]]
    else:
        bad = pd.DataFrame(columns=col_names)
    return TextTable(path=path, frame=frame, lines=good_idx + 1, names=col_names,
                     header_line=header_line, bad=bad, bad_lines=bad_idx + 1,
                     bad_nfields=fields[bad_idx])


def sniff_first_line(path: str | Path, nbytes: int = 65536) -> str:
    """The first non-blank line of a file (decoded leniently), '' for an empty file."""
    with open(path, "rb") as f:
        head = f.read(nbytes)
    for line in head.decode("utf-8", "replace").splitlines():
        if line.strip():
            return line.lstrip("\ufeff")
    return ""
