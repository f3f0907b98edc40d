"""The tiny forecaster training setup the training tests share (no tests): small generated
windows with random text features, the `:tiny` config pointed at them, the environment of
a training subprocess, and the rows of a run's metrics.jsonl.

The pytest fixtures built on these (the session's jax compilation cache, the session's
data, a trained workdir) are in tests/conftest.py.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from tests.window_fixtures import small_task, write_prepared

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "sumo_highway.py"
TEXT_DIM = 8
COUNTS = {"train": 32, "val": 12, "test": 12}


def make_data(root: Path, counts=None, *, seed: int = 0, missing_text: int = 2) -> Path:
    """Prepared windows in root/windows and random text features in root/text (the last
    `missing_text` rows of each split absent, one NaN row: unannotated windows)."""
    counts = counts or COUNTS
    task = small_task("highway", hist_steps=6, fut_steps=10)  # 5 Hz: horizons 1 s and 2 s
    write_prepared(root / "windows", task, counts, seed=seed)
    feats = root / "text" / "features" / "fake-encoder-max"
    feats.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for split, n in counts.items():
        table = rng.normal(size=(n - missing_text, TEXT_DIM)).astype(np.float32)
        table[1] = np.nan
        np.save(feats / f"{split}.npy", table)
    return root


def tiny_config(data: Path, **overrides):
    """configs/sumo_highway.py:tiny on make_data's folders; dotted keys override fields."""
    from cotdrive_jax.config_loader import load_config

    c = load_config(f"{CONFIG}:tiny")
    c.data.windows = str(data / "windows")
    c.data.text = str(data / "text")
    for key, value in overrides.items():
        node = c
        *path, last = key.split(".")
        for p in path:
            node = node[p]
        node[last] = value
    return c


def use_compile_cache(path: Path) -> Path:
    """Point this process's jax at a persistent compilation cache in `path` (every program,
    however fast to compile)."""
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    try:  # jax decides once per process whether to use the cache: ask it again
        from jax._src import compilation_cache

        compilation_cache.reset_cache()
    except (ImportError, AttributeError):
        pass
    return path


def child_env(cache: Path, devices: int = 1) -> dict:
    """The environment of a training subprocess that shares the compilation cache."""
    env = dict(os.environ)
    env.update(JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=str(cache),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0", PYTHONPATH=str(REPO))
    if devices > 1:  # (flags are part of the cache key: 1 device shares this process's)
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                            f" --xla_force_host_platform_device_count={devices}").strip()
    return env


def rows(workdir: Path, split: str | None = None) -> list[dict]:
    """The rows of workdir/metrics.jsonl (of one split)."""
    from cotdrive_jax.train import MetricsLog

    out = MetricsLog.read(Path(workdir) / "metrics.jsonl")
    return [r for r in out if split is None or r["split"] == split]
