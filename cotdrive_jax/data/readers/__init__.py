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
from collections.abc import Callable
from pathlib import Path

from cotdrive_jax.data import validate as V
from cotdrive_jax.data.readers.apolloscape import read_apolloscape
from cotdrive_jax.data.readers.commonroad import read_commonroad
from cotdrive_jax.data.readers.highd import read_highd
from cotdrive_jax.data.readers.ngsim import read_ngsim
from cotdrive_jax.data.tracks import TrackError, TrackTable

__all__ = ["READERS", "ReaderSpec", "export_cslstm_mat", "list_source_files",
           "read_apolloscape", "read_commonroad", "read_cslstm_mat", "read_highd",
           "read_ngsim", "read_source"]


def __getattr__(name: str):
    # cslstm_mat is imported lazily so `python -m cotdrive_jax.data.readers.cslstm_mat`
    # runs without runpy's "found in sys.modules" warning.
    if name in ("read_cslstm_mat", "export_cslstm_mat"):
        from cotdrive_jax.data.readers import cslstm_mat

        return getattr(cslstm_mat, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _read_cslstm_mat(path, **options) -> TrackTable:
    from cotdrive_jax.data.readers.cslstm_mat import read_cslstm_mat

    return read_cslstm_mat(path, **options)


@dataclasses.dataclass(frozen=True)
class ReaderSpec:
    read: Callable[..., TrackTable]
    patterns: tuple[str, ...]  # glob patterns for a directory
    numbered: bool  # True: the reader takes `recording=` (ids assigned by file order)
    whole_directory: bool = False  # True: the reader takes the directory itself


READERS: dict[str, ReaderSpec] = {
    "highd": ReaderSpec(read_highd, ("*_tracks.csv",), numbered=False),
    "ngsim": ReaderSpec(read_ngsim, ("*.txt", "*.csv"), numbered=True),
    "cslstm_mat": ReaderSpec(_read_cslstm_mat, ("*.mat",), numbered=False,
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


def read_source(kind: str, path: str | Path, *, skip_bad_tracks: bool = False,
                **options) -> TrackTable:
    """Read a file or a directory of files of one source kind into one TrackTable."""
    spec, path = _spec(kind), Path(path)
    if spec.whole_directory:
        return spec.read(path, skip_bad_tracks=skip_bad_tracks, **options)
    files = list_source_files(kind, path)
    tables: list[TrackTable] = []
    next_rec = int(options.pop("recording", 1))
    for f in files:
        if spec.numbered:
            t = spec.read(f, recording=next_rec, skip_bad_tracks=skip_bad_tracks, **options)
            recs = list(t.meta.get("files", {})) or [next_rec]
            next_rec = max(int(r) for r in recs) + 1
        else:
            t = spec.read(f, skip_bad_tracks=skip_bad_tracks, **options)
        tables.append(t)
    if len(tables) == 1:
        return tables[0]
    return _merge(tables, path)


def _merge(tables: list[TrackTable], path: Path) -> TrackTable:
    rates = {t.frame_rate for t in tables}
    if len(rates) > 1:
        raise TrackError(f"files at different frame rates {sorted(rates)} Hz; read them "
                         f"separately and resample", path=path)
    files: dict = {}
    for t in tables:
        dup = set(files) & set(t.meta.get("files", {}))
        if dup:
            r = sorted(dup)[0]
            raise TrackError(f"recording id {r} appears in {files[r]} and "
                             f"{t.meta['files'][r]}", path=path)
        files.update(t.meta.get("files", {}))
    out = TrackTable.concat(tables)
    meta = dict(out.meta)
    meta["files"] = files
    for key in ("recording_names", "recording_groups", "commonroad_version", "frame"):
        merged: dict = {}
        for t in tables:
            merged.update(t.meta.get(key, {}))
        if merged:
            meta[key] = merged
    meta.update(V.merge_reports([t.meta for t in tables]))
    out.meta = meta
    return out
