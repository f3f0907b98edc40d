"""What the viewer reads, lazily: windows, label filters, text records, per-window errors.

Nothing here loads a whole split. `WindowStore` holds the split's memory maps
(`store.load_split`: opening them reads only the .npy headers) and copies one window at a
time; a filter reads only the small columns it needs (lat, lon: one byte per window;
the target's agent type: one strided byte per window), once, on first use. `TextIndex`
finds window i's record in a text dataset's `{split}.jsonl` by bisecting byte offsets
(records are in window order, so ~log2(lines) short reads, whatever the file's size).
"Worst N" ranks a bounded, evenly spread sample of the selection (`sample_indices`); the
errors of that sample are computed once and cached (view/model.py for a workdir's model,
`cv_errors` here for constant velocity).

Every problem with a folder is a `ViewError`: one line naming the folder and why.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path

import numpy as np

from cotdrive_jax.baselines import constant_velocity
from cotdrive_jax.data import store
from cotdrive_jax.data import tasks as tasks_lib
from cotdrive_jax.data.tracks import AgentType

ANY = "any"
AGENT_TYPES = tuple(t.name.lower() for t in AgentType)
_INDEX = re.compile(rb'"index"\s*:\s*(\d+)')
_BLOCK = 1 << 16  # bisect until the range is this small, then read lines in order


def windows_fingerprint(root: str | Path) -> str:
    """text.build_dataset.windows_fingerprint (a hash of the windows' meta.json, recorded
    in every text dataset's meta.json), without importing build_dataset: its teacher
    imports pandas, half a second of the viewer's start (tests/test_view.py checks the
    two agree)."""
    return hashlib.sha256((Path(root) / "meta.json").read_bytes()).hexdigest()[:16]


def window_id(arrays: dict[str, np.ndarray], i: int) -> str:
    """text.build_dataset.window_id: "r<recording>-a<agent>-f<frame>" (a record's id)."""
    rec, agent, frame = (int(arrays[k][i]) for k in ("recording", "agent_id", "frame"))
    return f"r{rec}-a{agent}-f{frame}"


class ViewError(Exception):
    """A folder the viewer cannot use; the message is one line naming it and why."""


class WindowStore:
    """One split of a prepared windows folder, memory-mapped (`window(i)` copies one)."""

    def __init__(self, root: str | Path, split: str):
        self.root = Path(root)
        if not self.root.is_dir():
            raise ViewError(f"--windows {self.root}: no such folder")
        if not (self.root / "meta.json").is_file():
            raise ViewError(f"--windows {self.root}: not a prepared windows folder "
                            f"(no meta.json; run python -m cotdrive_jax.data.prepare)")
        self.meta = store.load_meta(self.root)
        self.task = store.task_from_meta(self.meta)
        self.splits = [s for s in tasks_lib.SPLITS if store.has_split(self.root, s)]
        if split not in self.splits:
            raise ViewError(f"--windows {self.root}: no {split!r} split (it has "
                            f"{', '.join(self.splits) or 'none'})")
        self.split = split
        self.arrays = store.load_split(self.root, split)
        self.n = store.split_len(self.root, split)
        self._columns: dict[str, np.ndarray] = {}
        self.horizons = horizons_s(self.task)

    def __len__(self) -> int:
        return self.n

    def window(self, i: int) -> dict[str, np.ndarray]:
        if not 0 <= int(i) < self.n:
            raise IndexError(f"window {i} is out of range: split {self.split!r} has "
                             f"{self.n} windows (ids 0..{self.n - 1})")
        return {k: np.array(v[int(i)]) for k, v in self.arrays.items()}

    def rows(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """Several windows (sorted indices read best), copied."""
        idx = np.asarray(idx, np.int64)
        return {k: np.asarray(v[idx]) for k, v in self.arrays.items()}

    def column(self, name: str) -> np.ndarray:
        """lat, lon or target_type of every window (read once, on first use)."""
        if name not in self._columns:
            if name == "target_type":
                col = np.asarray(self.arrays["agent_type"][:, 0])
            else:
                col = np.asarray(self.arrays[name])
            self._columns[name] = col
        return self._columns[name]

    def select(self, *, lat: str = ANY, lon: str = ANY,
               agent_type: str = ANY) -> np.ndarray | None:
        """Sorted indices of the windows matching the filters (None: every window)."""
        keep = None
        for column, names, value in (("lat", tasks_lib.LATERAL, lat),
                                     ("lon", tasks_lib.LONGITUDINAL, lon),
                                     ("target_type", AGENT_TYPES, agent_type)):
            if value in (None, "", ANY):
                continue
            if value not in names:
                raise ValueError(f"{column} filter {value!r}: one of {', '.join(names)}")
            hit = self.column(column) == names.index(value)
            keep = hit if keep is None else keep & hit
        return None if keep is None else np.flatnonzero(keep)


def sample_indices(selection: np.ndarray | None, n: int, limit: int) -> np.ndarray:
    """At most `limit` indices spread evenly over the selection (all of it if smaller)."""
    total = n if selection is None else len(selection)
    if total <= limit:
        return np.arange(n) if selection is None else np.asarray(selection)
    pos = np.unique(np.linspace(0, total - 1, limit).round().astype(np.int64))
    return pos if selection is None else np.asarray(selection)[pos]


def window_errors(pred: np.ndarray, fut: np.ndarray, fut_valid: np.ndarray,
                  horizon_steps: np.ndarray) -> dict[str, np.ndarray]:
    """Per-window errors of (B, T, 2) predictions: ade, fde (B,) and at_h (B, H), the
    displacement at each horizon step (NaN where that step has no ground truth): a
    window's RMSE at a horizon is this one error."""
    err = np.linalg.norm(np.asarray(pred, np.float64)[..., :2] - fut[..., :2], axis=-1)
    valid = np.asarray(fut_valid, bool)
    count = valid.sum(-1)
    ade = np.where(valid, err, 0.0).sum(-1) / np.maximum(count, 1)
    last = valid.shape[-1] - 1 - np.argmax(valid[:, ::-1], axis=-1)
    fde = err[np.arange(len(err)), last]
    none = count == 0
    at_h = np.where(valid[:, horizon_steps], err[:, horizon_steps], np.nan)
    return {"ade": np.where(none, np.nan, ade), "fde": np.where(none, np.nan, fde),
            "at_h": at_h}


def horizons_s(task: tasks_lib.TaskSpec) -> tuple[float, ...]:
    """metrics.default_horizons (whole seconds 1 .. floor(fut_steps / rate_hz)), without
    importing jax (metrics.py does): the page opens before any jax import."""
    return tuple(float(h) for h in
                 range(1, int(math.floor(task.fut_steps / task.rate_hz + 1e-9)) + 1))


def horizon_steps(task: tasks_lib.TaskSpec) -> np.ndarray:
    """Future step index of each horizon (metrics.py: round(h * rate_hz) - 1)."""
    return np.asarray([round(h * task.rate_hz) - 1 for h in horizons_s(task)], np.int64)


def cv_prediction(rows: dict[str, np.ndarray], task: tasks_lib.TaskSpec) -> np.ndarray:
    """Constant-velocity futures (B, T, 2) of a batch of windows (baselines.py)."""
    return constant_velocity(hist=rows["hist"], hist_valid=rows["hist_valid"],
                             fut_steps=task.fut_steps, dt=task.dt)


def cv_errors(windows: WindowStore, idx: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """Constant-velocity ADE of windows `idx` (read `chunk` at a time)."""
    out = np.zeros(len(idx))
    steps = horizon_steps(windows.task)
    for s in range(0, len(idx), chunk):
        part = np.asarray(idx[s:s + chunk])
        rows = {k: np.asarray(windows.arrays[k][part])
                for k in ("hist", "hist_valid", "fut", "fut_valid")}
        out[s:s + len(part)] = window_errors(cv_prediction(rows, windows.task), rows["fut"],
                                             rows["fut_valid"], steps)["ade"]
    return out


# ----------------------------------------------------------------------------- text
class TextIndex:
    """Records of one split of a text dataset (build_dataset / lm.annotate layout),
    found by window index without reading the file: `get(i)` bisects byte offsets."""

    def __init__(self, folder: str | Path, split: str, windows: WindowStore, *,
                 flag: str = "--text"):
        self.folder, self.flag, self.windows = Path(folder), flag, windows
        if not self.folder.is_dir():
            raise ViewError(f"{flag} {self.folder}: no such folder")
        meta_path = self.folder / "meta.json"
        if not meta_path.is_file():
            raise ViewError(f"{flag} {self.folder}: not a text dataset (no meta.json; build "
                            f"one with python -m cotdrive_jax.text.build_dataset)")
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise ViewError(f"{flag} {self.folder}: meta.json is not JSON ({e.msg})") from None
        self.meta = meta
        request = meta.get("request") or {}
        want = request.get("windows_fingerprint")
        have = windows_fingerprint(windows.root)
        wants = want if isinstance(want, list) else [want]
        if want is not None and have not in wants:
            made = request.get("windows")
            raise ViewError(f"{flag} {self.folder}: annotates another windows folder "
                            f"({made}), not --windows {windows.root} (their meta.json "
                            f"differ)")
        if meta.get("task") and meta["task"] != windows.task.name:
            raise ViewError(f"{flag} {self.folder}: a {meta['task']} text dataset, but "
                            f"--windows {windows.root} holds {windows.task.name} windows")
        self.path = self.folder / f"{split}.jsonl"
        self.split = split
        self.teacher = None

    @property
    def available(self) -> bool:
        return self.path.is_file()

    def get(self, index: int) -> dict | None:
        """Window `index`'s record, or None where the split (or the window) has none."""
        if not self.available:
            return None
        index = int(index)
        with self.path.open("rb") as f:
            f.seek(0, 2)
            lo, hi = 0, f.tell()
            while hi - lo > _BLOCK:
                mid = (lo + hi) // 2
                start, line = _line_from(f, mid)
                got = _index_of(line)
                if got is None or got >= index:
                    hi = mid
                else:
                    lo = start + len(line)
            f.seek(lo)
            for line in f:
                got = _index_of(line)
                if got is None:
                    continue
                if got == index:
                    rec = json.loads(line)
                    self._check(rec, index)
                    return rec
                if got > index:
                    return None
        return None

    def _check(self, rec: dict, index: int) -> None:
        if rec.get("id") is None or index >= self.windows.n:
            return
        want = window_id(self.windows.arrays, index)
        if rec["id"] != want:
            raise ViewError(f"{self.flag} {self.folder}: record {index} of {self.path.name} "
                            f"is window {rec['id']}, but window {index} of --windows "
                            f"{self.windows.root} is {want}: text from another windows "
                            f"folder")


def _line_from(f, pos: int) -> tuple[int, bytes]:
    """(offset, bytes) of the first whole line starting at or after `pos` (b"" at EOF)."""
    if pos == 0:
        f.seek(0)
        return 0, f.readline()
    f.seek(pos - 1)
    f.readline()  # the rest of the line holding pos - 1 (just b"\n" if pos starts one)
    start = f.tell()
    return start, f.readline()


def _index_of(line: bytes) -> int | None:
    m = _INDEX.search(line, 0, 400)
    return int(m.group(1)) if m else None


# ----------------------------------------------------------------------------- workdir
def check_workdir(workdir: str | Path, windows: WindowStore) -> dict:
    """The workdir's config.json (a dict), after checking it was trained on this task;
    reads JSON only (the model itself loads in view/model.py)."""
    workdir = Path(workdir)
    if not workdir.is_dir():
        raise ViewError(f"--workdir {workdir}: no such folder")
    path = workdir / "config.json"
    if not path.is_file():
        raise ViewError(f"--workdir {workdir}: not a training workdir (no config.json)")
    try:
        config = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ViewError(f"--workdir {workdir}: config.json is not JSON ({e.msg})") from None
    if not any((workdir / d).is_dir() and any((workdir / d).iterdir())
               for d in ("best", "checkpoints")):
        raise ViewError(f"--workdir {workdir}: no checkpoint (train first: python -m "
                        f"cotdrive_jax.train ... --workdir {workdir})")
    task, model = windows.task, config.get("model", {})
    family = "highway" if task.highway else "urban"
    want = config.get("task", "")
    have = {"hist_steps": task.hist_steps, "fut_steps": task.fut_steps,
            "num_agents": 1 + task.max_neighbours}
    got = {k: model.get(k) for k in have}
    if (want and want not in (family, task.name)) or any(
            got[k] is not None and got[k] != v for k, v in have.items()):
        shape = ", ".join(f"{k} {got[k]}" for k in have)
        mine = ", ".join(f"{k} {v}" for k, v in have.items())
        raise ViewError(f"--workdir {workdir}: trained on another task ({want or '?'}: "
                        f"{shape}) than --windows {windows.root} ({task.name}: {mine})")
    return config
