"""A training workdir's forecaster, run on the windows the viewer shows.

`ModelHandle(workdir, ...)` restores the best checkpoint (evaluate.restore_model; the
viewer builds it in a background thread, app.ModelSlot, so the page opens at once and
the modes appear when it is ready); `predict(rows)` gives every mode's trajectory and
probability. The language input is the
run's own kind of features: those of --text where it has the run's feature slug, else
those of the run's data.text folder when that annotates the same windows, else none (the
page says so). `sample_errors` scores the most probable mode of a bounded sample of
windows for "worst N", cached in WORKDIR/view/.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import jax
import numpy as np
from flax import nnx

from cotdrive_jax.data import forecast_inputs
from cotdrive_jax.data.feature_tables import load_features
from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL
from cotdrive_jax.forecaster_setup import restore_model
from cotdrive_jax.view.data import (
    WindowStore,
    horizon_steps,
    window_errors,
    windows_fingerprint,
)

log = logging.getLogger(__name__)
VIEW_BATCH = 1
ERROR_BATCH = 128


class ModelHandle:
    def __init__(self, workdir: str | Path, config: dict, *, text: str | Path | None = None):
        self.workdir, self.config = Path(workdir), config
        self.text = None if text is None else Path(text)
        self.note = ""
        self._tables: dict[tuple[str, str], np.ndarray | None] = {}
        config, graphdef, params, rest, info = restore_model(self.workdir)
        self.info = info
        self.num_lon = int(config.model.num_lon)
        self.text_dim = int(config.model.text_dim)
        self.slug = config.data.get("feature_slug", "") or None
        self.source = config.language.get("source", "teacher")
        params, rest = jax.device_get((params, rest))
        self._params, self._rest = params, rest

        @jax.jit
        def forward(p, r, batch):
            out = nnx.merge(graphdef, p, r)(batch)
            return out["traj"], jax.nn.softmax(out["mode_log_prob"], axis=-1)

        self._forward = forward

    def mode_names(self, num_modes: int) -> list[str]:
        if num_modes == 1:
            return ["single mode"]
        lon = LONGITUDINAL[:self.num_lon] if self.num_lon > 1 else ("",)
        return [f"{LATERAL[m // self.num_lon]} {lon[m % self.num_lon]}".strip()
                for m in range(num_modes)]

    # ------------------------------------------------------------------ text features
    def _table(self, windows: WindowStore) -> np.ndarray | None:
        """The feature table the model reads for this split (None: no language input)."""
        key = (str(windows.root), windows.split)
        if key in self._tables:
            return self._tables[key]
        table, self.note = None, "model run without text features (language.source none)"
        if self.source != "none":
            data = self.config.get("data", {})
            lang = self.config.get("language", {})
            run_text = lang.get("student_text") if self.source == "student" else \
                data.get("text")
            self.note = "model run without text features (none for these windows)"
            for folder in (self.text, run_text):
                if not folder or not (Path(folder) / "features").is_dir():
                    continue
                if not _annotates(Path(folder), windows.root):
                    continue
                try:
                    table = load_features(folder, windows.split, slug=self.slug, mmap=True)
                except (FileNotFoundError, ValueError):
                    continue
                if table.ndim != 2 or table.shape[1] != self.text_dim or \
                        len(table) > windows.n:
                    table = None
                    continue
                self.note = f"text features of {folder}"
                break
        self._tables[key] = table
        return table

    def _batch(self, rows: dict, idx: np.ndarray, table) -> dict:
        n = len(idx)
        feat = np.zeros((n, self.text_dim), np.float32)
        valid = np.zeros(n, bool)
        if table is not None:
            inside = idx < len(table)
            if inside.any():
                got = np.asarray(table[idx[inside]], np.float32)
                ok = np.isfinite(got).all(1)
                pos = np.flatnonzero(inside)[ok]
                feat[pos], valid[pos] = got[ok], True
        batch = {k: rows[k] for k in forecast_inputs.MODEL_FIELDS}
        return {**batch, "text_feat": feat, "text_valid": valid}

    def predict(self, windows: WindowStore, idx, rows: dict | None = None,
                batch_size: int = VIEW_BATCH) -> tuple[np.ndarray, np.ndarray]:
        """(traj (B, M, T, 5), prob (B, M)) of windows `idx` (sorted) of the split."""
        idx = np.atleast_1d(np.asarray(idx, np.int64))
        rows = windows.rows(idx) if rows is None else rows
        full = self._batch(rows, idx, self._table(windows))
        trajs, probs = [], []
        for s in range(0, len(idx), batch_size):
            part = {k: v[s:s + batch_size] for k, v in full.items()}
            part, real = forecast_inputs.pad_batch(part, batch_size)
            traj, prob = jax.device_get(self._forward(self._params, self._rest, part))
            trajs.append(np.asarray(traj)[:real])
            probs.append(np.asarray(prob)[:real])
        return np.concatenate(trajs), np.concatenate(probs)

    def sample_errors(self, windows: WindowStore, idx: np.ndarray) -> np.ndarray:
        """Most-probable-mode ADE of windows `idx`, cached in WORKDIR/view/."""
        idx = np.asarray(idx, np.int64)
        digest = hashlib.sha256(idx.tobytes()).hexdigest()[:12]
        name = (f"errors-{windows.split}-{windows_fingerprint(windows.root)}-"
                f"{self.info.get('checkpoint')}{self.info.get('step')}-{digest}.npy")
        path = self.workdir / "view" / name
        if path.is_file():
            return np.load(path)
        steps = horizon_steps(windows.task)
        out = np.zeros(len(idx))
        for s in range(0, len(idx), 1024):
            part = idx[s:s + 1024]
            rows = windows.rows(part)
            traj, prob = self.predict(windows, part, rows, batch_size=ERROR_BATCH)
            best = traj[np.arange(len(part)), prob.argmax(-1), :, :2]
            out[s:s + len(part)] = window_errors(best, rows["fut"], rows["fut_valid"],
                                                 steps)["ade"]
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp.npy")
            np.save(tmp, out)
            tmp.replace(path)
        except OSError as e:  # a read-only workdir: computed again next time
            log.warning("cannot cache errors in %s: %s", path.parent, e)
        return out


def _annotates(folder: Path, windows_root: Path) -> bool:
    try:
        want = json.loads((folder / "meta.json").read_text())["request"]["windows_fingerprint"]
    except (OSError, KeyError, TypeError, json.JSONDecodeError):
        return False
    wants = want if isinstance(want, list) else [want]
    return windows_fingerprint(windows_root) in wants
