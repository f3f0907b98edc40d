"""CS-LSTM `.mat` files (TrainSet.mat / ValSet.mat / TestSet.mat): import, export, CLI.

    python -m cotdrive_jax.data.readers.cslstm_mat export --source KIND --path P \
        --out DIR --seed S [--fractions 0.7 0.1 0.2] [--split random|id_threshold] \
        [--skip-bad-tracks] [--option key=value ...]

The format (preprocess_data.m of nachiket92/conv-social-pooling, read by its
`utils.ngsimDataset` and by STDAN, HLTP and others) and its numbers: cslstm_format.py.
Import (`read_cslstm_mat`, also `read_source("cslstm_mat", ...)`): cslstm_read.py.
Export of any TrackTable (`export_cslstm_mat`): cslstm_export.py, with preprocess_data.m's
labels and neighbour grid in cslstm_labels.py. This module is the command line: any
reader's source -> the three files and cslstm_ids.json.
"""

from __future__ import annotations

import argparse
import json
import sys

from cotdrive_jax import config_loader
from cotdrive_jax.data.readers import read_source
from cotdrive_jax.data.readers.cslstm_export import SPLIT_RULES, export_cslstm_mat
from cotdrive_jax.data.readers.cslstm_format import ID_MAP, SPLIT_FILES
from cotdrive_jax.data.readers.cslstm_labels import infer_lanes_from_bands
from cotdrive_jax.data.readers.cslstm_read import (
    median_speed_ftps,
    read_cslstm_mat,
)
from cotdrive_jax.data.splits import DEFAULT_FRACTIONS
from cotdrive_jax.data.tracks import TrackError

# The tests reach the reader's and the exporter's names through this module (`C.X`).
__all__ = ["ID_MAP", "SPLIT_FILES", "export_cslstm_mat",
           "infer_lanes_from_bands", "main", "median_speed_ftps", "read_cslstm_mat"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cotdrive_jax.data.readers.cslstm_mat",
                                 description="CS-LSTM .mat export of any supported source")
    sub = ap.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("export", help="read a source and write TrainSet/ValSet/TestSet.mat")
    ex.add_argument("--source", required=True, help="reader kind (highd, ngsim, ...)")
    ex.add_argument("--path", required=True, help="source file or directory")
    ex.add_argument("--out", required=True, help="output directory")
    ex.add_argument("--seed", type=int, required=True)
    ex.add_argument("--fractions", type=float, nargs=3, default=list(DEFAULT_FRACTIONS))
    ex.add_argument("--split", choices=SPLIT_RULES, default="auto")
    ex.add_argument("--skip-bad-tracks", action="store_true")
    ex.add_argument("--option", type=config_loader.option, action="append", default=[],
                    help="reader option key=value (repeatable)")
    args = ap.parse_args(argv)
    try:
        table = read_source(args.source, args.path, skip_bad_tracks=args.skip_bad_tracks,
                            **dict(args.option))
        summary = export_cslstm_mat(table, args.out, seed=args.seed,
                                    fractions=tuple(args.fractions), split=args.split)
    except (TrackError, ValueError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    summary["skipped_tracks"] = table.meta.get("skipped_tracks", 0)
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
