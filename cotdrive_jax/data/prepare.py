"""Tracks of any source -> labelled windows per split -> TFDS ArrayRecord build.

    python -m cotdrive_jax.data.prepare --source highd --path SCENES --task highway --out DIR

Sources are the reader names of `cotdrive_jax.data.readers` (highd, ngsim, cslstm_mat,
apolloscape, commonroad); the SUMO simulator writes highD (highway) and ApolloScape
(urban) files, so simulated and real data take the same path. The output directory
appears complete or not at all: everything is written into a temporary directory that is
renamed into place at the end. Rerunning with the same arguments on a complete output is
a no-op (the arguments are stored in meta.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time
from pathlib import Path

import numpy as np

from cotdrive_jax import __version__, cli_logging, config_loader
from cotdrive_jax.data import duplicates, store, tfds_builders
from cotdrive_jax.data.audit import LeakageCheck
from cotdrive_jax.data.readers import iter_source, merge_meta, merge_tables
from cotdrive_jax.data.splits import DEFAULT_FRACTIONS, RULES, RecordingStats, plan_splits
from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL, SPLITS, get_task, window_schema
from cotdrive_jax.data.track_spill import MEMORY_ROWS, TrackSpill
from cotdrive_jax.data.tracks import TrackError, TrackTable
from cotdrive_jax.data.windows import label_counts, make_windows, split_windows, window_span_s
from cotdrive_jax.io_utils import atomic_dir

log = logging.getLogger(__name__)


def prepare(*, source: str, path: str | Path, task: str, out: str | Path, seed: int = 0,
            skip_bad_tracks: bool = False, build_tfds: bool = True,
            fractions=DEFAULT_FRACTIONS, reader_options: dict | None = None,
            task_overrides: dict | None = None, force: bool = False,
            split_by: str = "auto", keep_duplicates: bool = False,
            chunk_rows: int = 250_000, shard_windows: int | None = None,
            spill_rows: int = MEMORY_ROWS) -> dict:
    """Run the whole preparation; returns the meta dict written to DIR/meta.json.

    Recordings that repeat another's trajectories are dropped (duplicates.py) unless
    `keep_duplicates`; the split rule is planned over the whole dataset (splits.py,
    `split_by`), and the leakage check (the share of val/test future points that are
    train inputs, audit.py) is recorded in meta.json. Windows are cut a group of
    recordings at a time (about `chunk_rows` rows at the task rate per group) and
    appended to each split's per-field files (store.py), so memory stays bounded (a
    window is ~4 KB: full highD is tens of GB of windows). The input is read once, a
    file at a time; the tables wait for the second pass in memory up to `spill_rows`
    rows and on disk past that (track_spill.py), so memory does not grow with the
    number of files. The TFDS copy is written in
    ArrayRecord shards of `shard_windows` windows (default tfds_builders.SHARD_WINDOWS).
    """
    out = Path(out).resolve()
    src = Path(path).resolve()
    if out == src or out in src.parents:
        raise ValueError(f"--out {out} would replace the input {src}: choose another output")
    spec = get_task(task, **(task_overrides or {}))
    request = {
        "source": source,
        "path": str(src),
        "inputs": input_fingerprint(path),
        "version": __version__,
        "task": dataclasses.asdict(spec),
        "seed": seed,
        "fractions": list(fractions),
        "skip_bad_tracks": skip_bad_tracks,
        "reader_options": reader_options or {},
        "tfds": build_tfds,
        "split_by": split_by,
        "keep_duplicates": keep_duplicates,
    }
    if not force and (out / "meta.json").exists():
        old = store.load_meta(out)
        if old.get("request") == request:
            log.info("%s is already prepared from these inputs and arguments; nothing to do",
                     out)
            return old

    t0 = time.perf_counter()
    with atomic_dir(out) as tmp:
        # Pass 1, a file at a time: what needs the whole dataset (the split plan, the
        # duplicates); the tables stay for pass 2 in a spill that goes to disk past
        # spill_rows rows, so memory holds about one file, not the dataset.
        spill = TrackSpill(tmp / "_tracks", memory_rows=spill_rows)
        stats, keys = RecordingStats(), duplicates.ContentKeys()
        metas, tracks = [], {}
        for t in iter_source(source, path, skip_bad_tracks=skip_bad_tracks,
                             **(reader_options or {})):
            t = t.sorted()
            stats.add(t)
            if not keep_duplicates:
                keys.add(t)
            tracks.update(_tracks_per_recording(t))
            metas.append(t.meta)
            spill.add(t)
        meta_in = metas[0] if len(metas) == 1 else merge_meta(metas, src)
        t_read = time.perf_counter() - t0
        found = keys.find()
        dropped = duplicates.describe(meta_in.get("recording_names") or {}, stats.rows,
                                      found)
        drop = [d["dropped"] for d in found]
        if found:
            log.warning("dropped %d recordings that repeat another's trajectories (%d "
                        "rows; --keep-duplicates keeps them): %s", len(found),
                        sum(d["rows"] for d in dropped),
                        ", ".join(f"{d['dropped']} = {d['copy_of']}" for d in dropped[:5])
                        + (", ..." if len(dropped) > 5 else ""))
            stats.drop(drop)
        frames = meta_in.get("frame") or {}
        if not spec.highway and "road" in frames.values():
            log.warning("%s: the tracks are in a road frame (a highway lanelet network); "
                        "the %s task's lateral labels are turns (heading change > %g deg) "
                        "and do not see lane changes: the highway task labels those", path,
                        task, spec.turn_deg)
        plan = plan_splits(stats, seed=seed, fractions=fractions, split_by=split_by,
                           span_s=window_span_s(spec))
        # Pass 2: windows of about chunk_rows task-rate rows at a time.
        writer = _WindowWriter(tmp, spec)
        leakage = LeakageCheck(spec)
        for part in _chunks(spill, spec, chunk_rows, drop, src):
            windows = make_windows(part, spec, seed=seed, fractions=fractions, plan=plan)
            parts = split_windows(windows)  # one copy per split, shared by both
            leakage.add_parts(parts)
            writer.add_parts(parts)
        writer.close()
        spill.close()
        t_windows = time.perf_counter() - t0 - t_read
        if writer.total == 0:
            raise ValueError(f"{path}: no windows for task {task!r} (tracks shorter than "
                             f"{spec.required_hist} history + {spec.min_fut_steps} future "
                             f"points at {spec.rate_hz} Hz?)")
        meta = {
            "request": request,
            "task": dataclasses.asdict(spec),
            "source": source,
            "seed": seed,
            "fractions": list(fractions),
            "split_rule": plan.rule,
            "split_plan": plan.describe(),
            "leakage": leakage.result(),
            "copies": leakage.copies(),
            "duplicates": dropped,
            "frame_rate": float(meta_in["frame_rate"]),
            "num_rows": int(sum(stats.rows.values())),
            "num_tracks": int(sum(n for r, n in tracks.items() if r in stats.rows)),
            "skipped_tracks": meta_in.get("skipped_tracks", 0),
            "lane_markings": {str(k): v for k, v in
                              meta_in.get("lane_markings", {}).items()},
            "counts": writer.counts,
            "labels": writer.labels,
            "agents_per_window": writer.agents / writer.total,
            "seconds": {"read": round(t_read, 3), "windows": round(t_windows, 3)},
            "spilled_tracks": spill.spilled,
            "version": __version__,
        }
        if build_tfds:

            shards = {"shard_windows": shard_windows} if shard_windows else {}
            tfds_builders.build_tfds(tmp, task=spec, **shards)
        store.save_meta(tmp, meta)  # last: a meta.json marks a complete directory
    return meta


def input_fingerprint(path: str | Path) -> list:
    """(name, bytes, mtime_ns) of each file in the input directory (for a file: in its
    directory, since readers take sibling files too: highD's tracksMeta, a .mat's id
    map): new or rewritten inputs make a rerun rebuild instead of reusing stale windows."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    files = sorted(p for p in folder.iterdir() if p.is_file())
    return [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in files if p.exists()]


def _tracks_per_recording(table: TrackTable) -> dict[int, int]:
    """{recording: number of tracks} of a table sorted by (recording, agent, frame)."""
    rec, agent = table["recording"], table["agent"]
    if not len(rec):
        return {}
    first = np.r_[True, (rec[1:] != rec[:-1]) | (agent[1:] != agent[:-1])]
    r, n = np.unique(rec[first], return_counts=True)
    return {int(a): int(b) for a, b in zip(r, n, strict=True)}


def _chunks(spill: TrackSpill, spec, chunk_rows: int, drop: list, path: Path):
    """The spill's tables, `drop` recordings left out, regrouped into whole recordings
    of about `chunk_rows` task-rate rows per chunk."""
    held, rows = [], 0.0
    for table in spill:
        if drop:
            table = duplicates.drop_recordings(table, drop)
        per_task_row = max(table.frame_rate / spec.rate_hz, 1.0)
        for part in _recording_groups(table, spec, chunk_rows):
            n = len(part) / per_task_row
            if held and rows + n > chunk_rows:
                yield _merged(held, path)
                held, rows = [], 0.0
            held.append(part)
            rows += n
    if held:
        yield _merged(held, path)


def _merged(tables: list[TrackTable], path: Path) -> TrackTable:
    return tables[0] if len(tables) == 1 else merge_tables(tables, path)


def _recording_groups(table: TrackTable, spec, chunk_rows: int):
    """Consecutive whole recordings, about `chunk_rows` task-rate rows per group."""
    rec = table["recording"]
    if len(rec) == 0:
        return
    starts = np.flatnonzero(np.r_[True, rec[1:] != rec[:-1]])
    ends = np.r_[starts[1:], len(rec)]
    per_task_row = max(table.frame_rate / spec.rate_hz, 1.0)
    lo, rows = starts[0], 0.0
    for s, e in zip(starts, ends, strict=True):
        if rows and rows + (e - s) / per_task_row > chunk_rows:
            yield table.take(slice(lo, s))
            lo, rows = s, 0.0
        rows += (e - s) / per_task_row
    yield table.take(slice(lo, len(rec)))


class _WindowWriter:
    """Appends each chunk's windows to its split's store files; tallies the meta."""

    def __init__(self, root: Path, task):
        self.writers = {name: store.SplitWriter(store.split_dir(root, name))
                        for name in SPLITS}
        self.schema = window_schema(task)
        self.counts = {name: 0 for name in SPLITS}
        self.labels = {name: {"lat": dict.fromkeys(LATERAL, 0),
                              "lon": dict.fromkeys(LONGITUDINAL, 0)} for name in SPLITS}
        self.total, self.agents = 0, 0.0

    def add_parts(self, parts: dict[str, dict[str, np.ndarray]]) -> None:
        """One chunk's windows as {split name: windows} (windows.split_windows)."""
        for name, part in parts.items():
            n = len(part["lat"])
            self.total += n
            self.agents += float(part["agent_valid"].sum())
            self.counts[name] += n
            for kind, c in label_counts(part).items():
                for label, v in c.items():
                    self.labels[name][kind][label] += v
            if n:
                self.writers[name].append(part)

    def close(self) -> None:
        for w in self.writers.values():
            w.close(self.schema)  # an empty split still gets its (empty) files


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--source", required=True,
                   help="reader: highd, ngsim, cslstm_mat, apolloscape, commonroad")
    p.add_argument("--path", required=True, help="file or directory of the source files")
    p.add_argument("--task", default="highway", help="highway, urban or nuscenes")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0, help="split seed")
    p.add_argument("--skip-bad-tracks", action="store_true",
                   help="drop tracks with bad rows instead of stopping, and report them")
    p.add_argument("--no-tfds", action="store_true", help="skip the TFDS ArrayRecord build")
    p.add_argument("--max-neighbours", type=int, default=None)
    p.add_argument("--stride", type=int, default=None,
                   help="a window every STRIDE task steps per track (default 1)")
    p.add_argument("--dt", type=float, default=None,
                   help="commonroad: time step to trust instead of the file's")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   type=config_loader.option,
                   help="a reader option, e.g. frame_rate=2.5, sort_rows=true, "
                        "check_units=false (repeatable)")
    p.add_argument("--split-by", default="auto", choices=RULES,
                   help="auto (default): the source's own split, else whole recording "
                        "groups (10 or more), else time blocks within each recording; "
                        "agent: CS-LSTM's split by vehicle id, which leaks futures")
    p.add_argument("--keep-duplicates", action="store_true",
                   help="keep recordings whose trajectories repeat another's")
    p.add_argument("--force", action="store_true", help="rebuild even if up to date")
    args = p.parse_args(argv)
    cli_logging.setup(fmt="%(levelname)s %(message)s")
    overrides = {k: v for k, v in (("max_neighbours", args.max_neighbours),
                                   ("stride", args.stride)) if v is not None}
    reader_options = {"dt": args.dt} if args.dt is not None else {}
    reader_options.update(args.option)
    try:
        meta = prepare(source=args.source, path=args.path, task=args.task, out=args.out,
                       seed=args.seed, skip_bad_tracks=args.skip_bad_tracks,
                       build_tfds=not args.no_tfds, reader_options=reader_options,
                       task_overrides=overrides, force=args.force,
                       split_by=args.split_by, keep_duplicates=args.keep_duplicates)
    except (TrackError, FileNotFoundError, ValueError) as e:
        # Bad input is the user's to fix: the message names file, row and column.
        p.exit(2, f"prepare: error: {e}\n")
    summary(meta, args.out)


def summary(meta: dict, out) -> None:
    """The counts, the split rule, the leakage check and the label balance per split."""
    c = meta["counts"]
    total = sum(c.values())
    print(f"{out}: {total} windows (train {c['train']}, val {c['val']}, test {c['test']}) "
          f"from {meta['num_tracks']} tracks, {meta['skipped_tracks']} skipped")
    dup = meta.get("duplicates") or []
    if dup:
        print(f"  duplicates: {len(dup)} recordings dropped as copies of others "
              f"({sum(d['rows'] for d in dup)} rows)")
    leak = meta.get("leakage") or {}
    copies = meta.get("copies") or {}
    print(f"  split: {meta.get('split_rule')}; leakage (val/test future points among "
          f"train inputs): " + ", ".join(f"{k} {v:.2%}" for k, v in leak.items())
          + "; copies of train windows: " + ", ".join(f"{k} {v:.2%}"
                                                      for k, v in copies.items()))
    print(f"  {'':6}{'lat keep/left/right':>24}{'lon keep/decel/accel':>24}")
    for s in SPLITS:
        cells = []
        for kind, names in (("lat", LATERAL), ("lon", LONGITUDINAL)):
            v = [meta["labels"][s][kind][n] for n in names]
            share = "/".join(f"{x / max(sum(v), 1):.0%}" for x in v)
            cells.append(f"{share:>24}")
        print(f"  {s:<6}" + "".join(cells))


if __name__ == "__main__":
    main()
