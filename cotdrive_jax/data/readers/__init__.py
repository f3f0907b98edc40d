"""Readers for real trajectory formats, each returning a `TrackTable`.

`read_source(kind, path, *, skip_bad_tracks=False, **options)` dispatches by format name:

| kind          | files (when `path` is a directory)      | recording ids                     |
|---------------|------------------------------------------|-----------------------------------|
| `highd`       | `*_tracks.csv` (+ its two meta files)    | recordingMeta `id`                |
| `ngsim`       | `*.txt`, `*.csv`                         | 1, 2, ... per file (and Location) |
| `cslstm_mat`  | TrainSet/ValSet/TestSet.mat (or `*.mat`) | datasetId (or the id map's)       |
| `apolloscape` | `*.txt`                                  | 1, 2, ... per file                |
| `commonroad`  | `*.xml`                                  | 1, 2, ... per file                |

Directories are not searched recursively; files are taken in sorted name order, so the
numbering is stable. `meta["files"]` maps each recording id to its file (and
`meta["recording_names"]` to a readable name). `options` go to the reader (see each
module: e.g. `frame_rate=` / `check_rate=` for apolloscape, `dt=` for commonroad,
`sort_rows=` / `reference=` ("centre" or "front" bumper) for ngsim, `check_units=` for
cslstm_mat). Bad input raises `TrackError` (file, line, column); with
`skip_bad_tracks=True` bad tracks are dropped and counted in
`meta["skipped_tracks"]` / `meta["skipped_track_reasons"]` (see
`cotdrive_jax.data.validate`). All files of one call must share one frame rate.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from pathlib import Path

from cotdrive_jax.data import validate as V
from cotdrive_jax.data.readers.apolloscape import read_apolloscape
from cotdrive_jax.data.readers.commonroad import read_commonroad
from cotdrive_jax.data.readers.cslstm_export import export_cslstm_mat
from cotdrive_jax.data.readers.cslstm_read import read_cslstm_mat
from cotdrive_jax.data.readers.highd import read_highd
from cotdrive_jax.data.readers.ngsim import read_ngsim
from cotdrive_jax.data.tracks import TrackError, TrackTable

__all__ = ["READERS", "ReaderSpec", "export_cslstm_mat", "list_source_files",
           "read_apolloscape", "read_commonroad", "read_cslstm_mat", "read_highd",
           "iter_source", "merge_meta", "merge_tables", "read_ngsim",
           "read_source"]


@dataclasses.dataclass(frozen=True)
class ReaderSpec:
    read: Callable[..., TrackTable]
    patterns: tuple[str, ...]  # glob patterns for a directory
    numbered: bool  # True: the reader takes `recording=` (ids assigned by file order)
    whole_directory: bool = False  # True: the reader takes the directory itself


READERS: dict[str, ReaderSpec] = {
    "highd": ReaderSpec(read_highd, ("*_tracks.csv",), numbered=False),
    "ngsim": ReaderSpec(read_ngsim, ("*.txt", "*.csv"), numbered=True),
    "cslstm_mat": ReaderSpec(read_cslstm_mat, ("*.mat",), numbered=False,
                             whole_directory=True),
    "apolloscape": ReaderSpec(read_apolloscape, ("*.txt",), numbered=True),
    "commonroad": ReaderSpec(read_commonroad, ("*.xml",), numbered=True),
}


def _spec(kind: str) -> ReaderSpec:
    try:
        return READERS[kind.lower()]
    except KeyError:
        raise ValueError(f"unknown source kind {kind!r}; known: {sorted(READERS)}") from None


def list_source_files(kind: str, path: str | Path) -> list[Path]:
    """The files `read_source(kind, path)` reads, in order."""
    spec, path = _spec(kind), Path(path)
    if not path.exists():
        raise TrackError("no such file or directory", path=path)
    if not path.is_dir():
        return [path]
    files = sorted({p for pat in spec.patterns for p in path.glob(pat) if p.is_file()})
    if not files:
        raise TrackError(f"no {kind} files ({', '.join(spec.patterns)}) in the directory",
                         path=path)
    return files


def iter_source(kind: str, path: str | Path, *, skip_bad_tracks: bool = False,
                **options) -> Iterator[TrackTable]:
    """The tables `read_source` merges, one per file (a whole-directory kind: one), in
    file order and numbered as `read_source` numbers them: for data larger than memory
    (prepare reads one file at a time)."""
    spec, path = _spec(kind), Path(path)
    if spec.whole_directory:
        yield spec.read(path, skip_bad_tracks=skip_bad_tracks, **options)
        return
    files = list_source_files(kind, path)
    next_rec = int(options.pop("recording", 1))
    for f in files:
        if spec.numbered:
            t = spec.read(f, recording=next_rec, skip_bad_tracks=skip_bad_tracks, **options)
            recs = list(t.meta.get("files", {})) or [next_rec]
            next_rec = max(int(r) for r in recs) + 1
        else:
            t = spec.read(f, skip_bad_tracks=skip_bad_tracks, **options)
        yield t


def read_source(kind: str, path: str | Path, *, skip_bad_tracks: bool = False,
                **options) -> TrackTable:
    """Read a file or a directory of files of one source kind into one TrackTable."""
    tables = list(iter_source(kind, path, skip_bad_tracks=skip_bad_tracks, **options))
    if len(tables) == 1:
        return tables[0]
    return merge_tables(tables, Path(path))


def merge_tables(tables: list[TrackTable], path: Path) -> TrackTable:
    """One table of several files' tables (their meta merged by `merge_meta`)."""
    meta = merge_meta([t.meta for t in tables], path)
    out = TrackTable.concat(tables)
    out.meta = meta
    return out


def merge_meta(metas: list[dict], path: Path) -> dict:
    """The meta of several files' tables as one: per-recording maps merged, skip reports
    summed; refuses different frame rates and a recording id in two files."""
    rates = {float(m["frame_rate"]) for m in metas}
    if len(rates) > 1:
        raise TrackError(f"files at different frame rates {sorted(rates)} Hz; read them "
                         f"separately and resample", path=path)
    files: dict = {}
    for m in metas:
        dup = set(files) & set(m.get("files", {}))
        if dup:
            r = sorted(dup)[0]
            raise TrackError(f"recording id {r} appears in {files[r]} and "
                             f"{m['files'][r]}", path=path)
        files.update(m.get("files", {}))
    meta = dict(metas[0])
    meta["files"] = files
    for key in ("lane_markings", "recording_names", "recording_groups",
                "commonroad_version", "frame"):
        merged: dict = {}
        for m in metas:
            merged.update(m.get(key, {}))
        if merged:
            meta[key] = merged
    meta.update(V.merge_reports(metas))
    return meta
