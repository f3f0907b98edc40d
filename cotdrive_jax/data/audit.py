"""Checks of prepared windows against their own trajectories: leakage, copies, labels.

    python -m cotdrive_jax.data.audit DIR [--json OUT]

A split is only a fair test when nothing the model is tested on was an input in
training. Every window names its points: the target's and neighbours' history steps
(inputs) and the target's future steps (what is predicted). A point is keyed by
(recording, agent id, task time step): exact, so two vehicles that happen to share an id
and a place in different recordings (simulated traffic enters at the same spots) never
count. A recording duplicated under a second file name is a different matter, found by
its content: `copies` keys each window by (agent id, t0 step, origin on a
`POSITION_GRID_M` grid), across recordings (prepare drops such recordings first,
duplicates.py).

Figures, per split (units: fractions of windows or points, metres):

- `leak_points`: the fraction of the split's distinct future points that are input
  points (target or neighbour history) of some train window. 0 for a leak-free split.
- `leak_windows_any` / `leak_windows_all`: windows with at least one / every valid
  future point among the train inputs.
- `copies`: windows whose target, t0 step and origin equal a train window's (an exact
  copy, e.g. from a duplicated recording).
- `standing` / `standing_turns`: targets that stay within `STANDING_PATH_M` of their t0
  position over the valid history and future, and how many carry a left/right label.
- `sideways` / `sideways_keep`: targets whose last valid future point lies more than
  `HALF_LANE_M` to either side of the target frame's forward axis, and how many of
  those are labelled keep.
- `history_ahead`: moving targets (speed >= `MOVING_MPS` at t0) whose history does not
  lie behind them (mean history forward coordinate >= 0): a wrong frame rotation.

Memory: the train input keys (8 bytes per distinct point) plus one shard at a time.
`LeakageCheck` is the same point check as a streaming accumulator for `prepare`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from cotdrive_jax.data import store
from cotdrive_jax.data.labels import HALF_LANE_M, KEEP, path_extent
from cotdrive_jax.data.splits import hash_ints
from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL, SPLITS, TaskSpec
from cotdrive_jax.data.windows import split_windows
from cotdrive_jax.io_utils import write_json

POSITION_GRID_M = 0.05  # world positions are keyed on this grid (metres; float32
# offsets keep ~1e-5 m, so true copies agree, and a same-id vehicle elsewhere does not)
STANDING_PATH_M = 1.0  # within this of its t0 position all window long: standing
MOVING_MPS = 2.0  # "moving" for the history-behind check (m/s at t0)


def point_keys(recording: np.ndarray, agent: np.ndarray, step: np.ndarray) -> np.ndarray:
    """uint64 key of (recording, agent id, task step)."""
    return hash_ints(recording, agent, step)


def content_keys(agent: np.ndarray, step: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """uint64 key of (agent id, task step, world position on the grid), any recording."""
    return hash_ints(agent, step, np.round(xy[..., 0] / POSITION_GRID_M),
                     np.round(xy[..., 1] / POSITION_GRID_M))


def _t0_step(windows: dict, rate_hz: float) -> np.ndarray:
    return np.round(windows["t0"] * rate_hz).astype(np.int64)


def input_keys(windows: dict, task: TaskSpec) -> np.ndarray:
    """Distinct keys of every valid history point (target and neighbours)."""
    if len(windows["lat"]) == 0:
        return np.zeros(0, np.uint64)
    h = task.hist_steps
    ids = np.concatenate([windows["agent_id"][:, None], windows["neighbour_id"]], 1)
    shape = ids.shape + (h,)
    step = _t0_step(windows, task.rate_hz)[:, None, None] + np.arange(-(h - 1), 1)
    rec = windows["recording"][:, None, None]
    keys = point_keys(np.broadcast_to(rec, shape), np.broadcast_to(ids[:, :, None], shape),
                      np.broadcast_to(step, shape))
    return np.unique(keys[windows["hist_valid"]])


def future_keys(windows: dict, task: TaskSpec) -> np.ndarray:
    """(W, F) keys of the target's future points (masked ones are arbitrary)."""
    f = task.fut_steps
    step = _t0_step(windows, task.rate_hz)[:, None] + np.arange(1, f + 1)
    return point_keys(np.broadcast_to(windows["recording"][:, None], step.shape),
                      np.broadcast_to(windows["agent_id"][:, None], step.shape), step)


def copy_keys(windows: dict, task: TaskSpec) -> np.ndarray:
    """(W,) content key of (target, t0 step, origin): equal keys are the same window,
    whichever recording holds it."""
    return content_keys(windows["agent_id"], _t0_step(windows, task.rate_hz),
                        windows["origin"])


class LeakageCheck:
    """Streaming: `add` windows of any split (a `split` field), or `add_parts` the
    {split name: windows} that `windows.split_windows` made of them. `result()` gives the
    fraction of distinct val / test future points that are train input points;
    `copies()` the fraction of val / test windows that are exact copies of a train
    window (by content, across recordings). Memory: 8 bytes per distinct train input
    point and per val / test future point and window."""

    def __init__(self, task: TaskSpec):
        self.task = task
        self.train = np.zeros(0, np.uint64)
        self.train_copies = np.zeros(0, np.uint64)
        self.future = {name: np.zeros(0, np.uint64) for name in SPLITS[1:]}
        self.windows = {name: [] for name in SPLITS[1:]}

    def add(self, windows: dict) -> None:
        self.add_parts(split_windows(windows))

    def add_parts(self, parts: dict[str, dict]) -> None:
        train = parts["train"]
        self.train = np.union1d(self.train, input_keys(train, self.task))
        self.train_copies = np.union1d(self.train_copies, copy_keys(train, self.task))
        for name in SPLITS[1:]:
            part = parts[name]
            if len(part["lat"]):
                fk = future_keys(part, self.task)[part["fut_valid"]]
                self.future[name] = np.union1d(self.future[name], fk)
                self.windows[name].append(copy_keys(part, self.task))

    def result(self) -> dict[str, float]:
        out = {}
        for name, fk in self.future.items():
            out[name] = float(np.isin(fk, self.train).mean()) if len(fk) else 0.0
        return out

    def copies(self) -> dict[str, float]:
        out = {}
        for name, parts in self.windows.items():
            keys = np.concatenate(parts) if parts else np.zeros(0, np.uint64)
            out[name] = float(np.isin(keys, self.train_copies).mean()) if len(keys) else 0.0
        return out


def _path_extent(windows: dict) -> np.ndarray:
    """Metres from the target's t0 position to its farthest valid history or future
    point (labels.path_extent, the measure of the standing rule)."""
    pts = np.concatenate([windows["hist"][:, 0, :, :2], windows["fut"]], 1)
    valid = np.concatenate([windows["hist_valid"][:, 0], windows["fut_valid"]], 1)
    return path_extent(pts[..., 0], pts[..., 1], valid)


def label_checks(windows: dict) -> dict[str, int]:
    """Counts of windows whose labels or frame disagree with their own trajectory."""
    lat = windows["lat"]
    fv = windows["fut_valid"]
    has_fut = fv.any(-1)
    last = np.where(has_fut, fv.shape[1] - 1 - np.argmax(fv[:, ::-1], -1), 0)
    end_right = windows["fut"][np.arange(len(lat)), last, 0] * has_fut
    sideways = np.abs(end_right) > HALF_LANE_M
    standing = _path_extent(windows) < STANDING_PATH_M
    hv = windows["hist_valid"][:, 0]
    hist_fwd = (windows["hist"][:, 0, :, 1] * hv).sum(-1) / np.maximum(hv.sum(-1), 1)
    speed0 = windows["hist"][:, 0, -1, 3]
    moving = (speed0 >= MOVING_MPS) & (hv.sum(-1) >= 2)
    return {
        "windows": int(len(lat)),
        "standing": int(standing.sum()),
        "standing_turns": int((standing & (lat != KEEP)).sum()),
        "sideways": int(sideways.sum()),
        "sideways_keep": int((sideways & (lat == KEEP)).sum()),
        "moving": int(moving.sum()),
        "history_ahead": int((moving & (hist_fwd >= 0)).sum()),
    }


def audit(root: str | Path) -> dict:
    """The module docstring's figures for a prepared directory, per split."""
    meta = store.load_meta(root)
    task = store.task_from_meta(meta)
    train_inputs = np.zeros(0, np.uint64)
    train_copies = np.zeros(0, np.uint64)
    report: dict = {}
    for part in store.iter_split(root, "train"):
        if part:
            train_inputs = np.union1d(train_inputs, input_keys(part, task))
            train_copies = np.union1d(train_copies, copy_keys(part, task))
    for name in SPLITS:
        fig = {"windows": 0, "lat": dict.fromkeys(LATERAL, 0),
               "lon": dict.fromkeys(LONGITUDINAL, 0)}
        fut_points = np.zeros(0, np.uint64)
        leak_any = leak_all = copies = 0
        checks: dict[str, int] = {}
        for part in store.iter_split(root, name):
            if not part or len(part["lat"]) == 0:
                continue
            for kind, names in (("lat", LATERAL), ("lon", LONGITUDINAL)):
                for i, n in enumerate(names):
                    fig[kind][n] += int((part[kind] == i).sum())
            for k, v in label_checks(part).items():
                checks[k] = checks.get(k, 0) + v
            if name != "train":
                fk = future_keys(part, task)
                fv = part["fut_valid"]
                hit = np.isin(fk, train_inputs) & fv
                leak_any += int(hit.any(-1).sum())
                leak_all += int((hit.sum(-1) == fv.sum(-1))[fv.any(-1)].sum())
                fut_points = np.union1d(fut_points, fk[fv])
                copies += int(np.isin(copy_keys(part, task), train_copies).sum())
        fig.update(checks)
        fig["windows"] = checks.get("windows", 0)
        if name != "train":
            n = max(fig["windows"], 1)
            fig["leak_points"] = (float(np.isin(fut_points, train_inputs).mean())
                                  if len(fut_points) else 0.0)
            fig["leak_windows_any"] = leak_any / n
            fig["leak_windows_all"] = leak_all / n
            fig["copies"] = copies / n
        report[name] = fig
    return report


def format_report(report: dict) -> str:
    """A plain-text table of `audit`'s figures."""
    lines = []
    head = (f"{'split':<6}{'windows':>9}  {'lat keep/left/right':<22}{'leak pts':>9}"
            f"{'leak win':>9}{'copies':>8}{'standing turns':>16}{'sideways keep':>15}"
            f"{'hist ahead':>12}")
    lines.append(head)
    for name, fig in report.items():
        lat = "/".join(str(fig["lat"][n]) for n in LATERAL)
        leak = (f"{fig['leak_points']:>9.1%}{fig['leak_windows_any']:>9.1%}"
                f"{fig['copies']:>8.1%}" if "leak_points" in fig else f"{'-':>9}{'-':>9}{'-':>8}")
        lines.append(
            f"{name:<6}{fig['windows']:>9}  {lat:<22}{leak}"
            f"{_ratio(fig, 'standing_turns', 'standing'):>16}"
            f"{_ratio(fig, 'sideways_keep', 'sideways'):>15}"
            f"{_ratio(fig, 'history_ahead', 'moving'):>12}")
    return "\n".join(lines)


def _ratio(fig: dict, part: str, whole: str) -> str:
    return f"{fig.get(part, 0)}/{fig.get(whole, 0)}"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("root", help="a prepared windows directory")
    p.add_argument("--json", default=None, help="also write the figures here")
    args = p.parse_args(argv)
    report = audit(args.root)
    print(format_report(report))
    if args.json:
        write_json(args.json, report)


if __name__ == "__main__":
    main()
