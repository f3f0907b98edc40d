"""Reading the text-feature tables that text.features writes beside a text dataset.

    table = load_features(TEXT, "train")            # float32 (N, hidden), row i = window i
    table = load_features(TEXT, "test", slug="all-minilm-l6-v2-...-max", mmap=True)

Layout: `TEXT/features/<slug>/{split}.npy`, one folder per (encoder, pool) pair; rows of
windows the dataset did not annotate are NaN. The data layer reads them for the
forecaster's batches (`forecast_inputs.text_features`); writing them is the text layer's
job (`text.features.encode_dataset`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def load_features(dataset_dir: str | Path, split: str, *, slug: str | None = None,
                  mmap: bool = False) -> np.ndarray:
    """float32 (N, hidden) features of a split; `slug` picks the encoder folder (needed only
    when features/ holds more than one); `mmap`: a read-only memory map, not a copy."""
    base = Path(dataset_dir) / "features"
    if slug is None:
        found = sorted(p.name for p in base.iterdir() if p.is_dir()) if base.is_dir() else []
        if not found:
            raise FileNotFoundError(f"{base}: no features; run python -m "
                                    f"cotdrive_jax.text.features --dataset {dataset_dir}")
        if len(found) > 1:
            raise ValueError(f"{base}: features of several encoders {found}; pass slug=")
        slug = found[0]
    path = base / slug / f"{split}.npy"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no features for split {split!r}; run python -m "
                                f"cotdrive_jax.text.features --dataset {dataset_dir}")
    return np.load(path, mmap_mode="r" if mmap else None)
