"""The annotation's parsed fields as numbers: a feature table in place of the encoder's.

    python -m cotdrive_jax.text.field_features --dataset DIR     # -> DIR/features/fields/

The language ablation's fourth variant (docs/language_ablation.md): the forecaster reads
what the teacher said (its Maneuver, Risk and Future points) as a small vector instead of
MiniLM's 384-d embedding of the sentence. Where the MiniLM variant fails and this one
gains, the encoder loses the information; where both fail, the annotation has none the
history lacks.

Row i of `features/fields/{split}.npy` belongs to the record with `index` i (the layout
of `features.load_features`, so `--config.data.feature_slug=fields` trains on it); its
columns (FIELD_NAMES):

    lat_keep, lat_left, lat_right                      one-hot Maneuver lateral
    lon_keep, lon_decelerate, lon_accelerate           one-hot Maneuver longitudinal
    risk_low, risk_medium, risk_high                   one-hot Risk level
    future_x_<h>s, future_y_<h>s for each Future h     metres, target frame

Every column is standardised with the train split's mean and standard deviation
(written to `features/fields/stats.json`): the Future points reach 150 m, which would
swamp the one-hot columns in the fusion's first Linear layer. A record that does not
parse (a student's garbled answer) gets a NaN row: no language input for that window, as
for the encoder's features.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL
from cotdrive_jax.io_utils import atomic_path
from cotdrive_jax.text.dialogue import (
    RISK_LEVELS,
    SectionError,
    annotation_future,
    annotation_maneuver,
    annotation_risk,
)
from cotdrive_jax.text.features import iter_split

SLUG = "fields"
SPLITS = ("train", "val", "test")


def field_names(horizons: Sequence[float]) -> list[str]:
    names = [f"lat_{c}" for c in LATERAL] + [f"lon_{c}" for c in LONGITUDINAL]
    names += [f"risk_{r}" for r in RISK_LEVELS]
    for h in horizons:
        names += [f"future_x_{h:g}s", f"future_y_{h:g}s"]
    return names


def annotation_vector(text: str, horizons: Sequence[float] | None = None
                      ) -> tuple[np.ndarray, tuple[float, ...]] | None:
    """(unstandardised vector, Future horizons) of one annotation; None where it does
    not parse or its horizons differ from `horizons`."""
    try:
        lat, lon = annotation_maneuver(text)
        risk = annotation_risk(text)
        future = annotation_future(text)
    except SectionError:
        return None
    hs = tuple(float(h) for h, _, _ in future)
    if horizons is not None and hs != tuple(horizons):
        return None
    vec = np.zeros(9 + 2 * len(hs), np.float32)
    vec[LATERAL.index(lat)] = 1
    vec[3 + LONGITUDINAL.index(lon)] = 1
    vec[6 + RISK_LEVELS.index(risk)] = 1
    vec[9:] = np.asarray([[x, y] for _, x, y in future], np.float32).reshape(-1)
    return vec, hs


def _raw_table(path: Path, horizons) -> tuple[np.ndarray, tuple[float, ...], int]:
    """(rows, dim) unstandardised table of a split file (NaN rows where none parses),
    its horizons and the number of records that did not parse."""
    rows: dict[int, np.ndarray] = {}
    bad = 0
    for _, index, text in iter_split(path, "annotation"):
        got = annotation_vector(text, horizons)
        if got is None:
            bad += 1
            continue
        rows[index], horizons = got
    if horizons is None:
        raise ValueError(f"{path}: no annotation parses; nothing to take fields from")
    n = max(rows) + 1 if rows else 0
    table = np.full((n, 9 + 2 * len(horizons)), np.nan, np.float32)
    for i, v in rows.items():
        table[i] = v
    return table, horizons, bad


def encode_fields(dataset_dir: str | Path) -> dict:
    """Writes features/fields/{split}.npy for every split file present (train first: its
    statistics standardise all) and stats.json; returns the summary."""
    root = Path(dataset_dir)
    files = {s: root / f"{s}.jsonl" for s in SPLITS if (root / f"{s}.jsonl").is_file()}
    if "train" not in files:
        raise FileNotFoundError(f"{root}: no train.jsonl (the standardisation is fitted on "
                                f"the train split)")
    out = root / "features" / SLUG
    out.mkdir(parents=True, exist_ok=True)
    horizons, mean, std, summary = None, None, None, {}
    for split, path in files.items():
        table, horizons, bad = _raw_table(path, horizons)
        if mean is None:
            ok = np.isfinite(table).all(1)
            mean = table[ok].mean(0)
            std = np.maximum(table[ok].std(0), 1e-3)  # a constant column stays 0
        table = (table - mean) / std
        with atomic_path(out / f"{split}.npy") as tmp, open(tmp, "wb") as f:
            np.save(f, table.astype(np.float32))  # a file object: no ".npy" appended
        summary[split] = {"rows": len(table), "unparsed": bad,
                          "annotated": int(np.isfinite(table).all(1).sum())}
    stats = {"fields": field_names(horizons), "mean": mean.tolist(), "std": std.tolist(),
             "fitted_on": "train", "splits": summary}
    with atomic_path(out / "stats.json") as tmp:
        tmp.write_text(json.dumps(stats, indent=1) + "\n")
    return stats


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m cotdrive_jax.text.field_features",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", type=Path, required=True, help="folder with {split}.jsonl")
    args = p.parse_args(argv)
    stats = encode_fields(args.dataset)
    for split, s in stats["splits"].items():
        print(f"{split}: {s['annotated']} of {s['rows']} rows, {s['unparsed']} unparsed")
    print(f"{len(stats['fields'])} columns -> {args.dataset / 'features' / SLUG}")


if __name__ == "__main__":
    main()
