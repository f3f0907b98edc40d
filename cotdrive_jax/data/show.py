"""Draw one prepared window: lanes, agents, histories, the target's true future.

    python -m cotdrive_jax.data.show --data DIR --window ID [--split test] --out PNG
    python -m cotdrive_jax.data.show --data DIR --agent A --frame F [--recording R] ...

`--window ID` is the window's index within the split's arrays (`DIR/windows/{split}/`,
row ID of every field; the same index as record ID of the TFDS build), 0-based.
`--agent/--frame` instead finds the window whose target is agent A at source frame F
(and recording R where several recordings have one).

Everything is drawn in the window's target frame (tasks.py): metres, origin at the
target at t0, +y forward, +x to the target's right. Headings (feature 2) are relative to
the forward axis: 0 points +y, positive turns left (towards -x), so an agent with
heading h points along (-sin h, cos h). Lane lines come from meta["lane_markings"]
[str(recording)]: y values of lines along the normalised world's x axis (a flat list, or
a dict of such lists, one per carriageway, of which the one spanning the target is
drawn: see `lane_lines_world`); each is mapped world -> target frame
with the window's `origin` and `theta` (the world heading of forward):
d = p - origin, local_x = d . (sin theta, -cos theta), local_y = d . (cos theta, sin
theta). Masked steps and agents (hist_valid / fut_valid / agent_valid False) are never
drawn. `plot_window(window, meta, ax)` is the reusable part (notebooks);
`save_window_png` writes a PNG atomically.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cotdrive_jax.data import store
from cotdrive_jax.data import tasks as tasks_lib
from cotdrive_jax.data.tracks import AgentType
from cotdrive_jax.io_utils import atomic_path

TYPE_COLOURS = {
    AgentType.UNKNOWN: "tab:gray",
    AgentType.CAR: "tab:blue",
    AgentType.TRUCK: "tab:orange",
    AgentType.BUS: "tab:purple",
    AgentType.MOTORCYCLE: "tab:olive",
    AgentType.BICYCLE: "tab:green",
    AgentType.PEDESTRIAN: "tab:pink",
}
TARGET_COLOUR = "tab:red"
# (length, width) in metres drawn where the source gives no size.
DEFAULT_SIZE = {
    AgentType.UNKNOWN: (4.5, 1.8),
    AgentType.CAR: (4.5, 1.8),
    AgentType.TRUCK: (12.0, 2.5),
    AgentType.BUS: (12.0, 2.5),
    AgentType.MOTORCYCLE: (2.0, 0.8),
    AgentType.BICYCLE: (1.8, 0.6),
    AgentType.PEDESTRIAN: (0.6, 0.6),
}


def _agent_type(code: int) -> AgentType:
    try:
        return AgentType(int(code))
    except ValueError:
        return AgentType.UNKNOWN


def _name(names: tuple[str, ...], i) -> str:
    i = int(i)
    return names[i] if 0 <= i < len(names) else f"?{i}"


def _flatten_numbers(obj) -> list[float]:
    """All numbers in a list / dict / nested mix of them (lane line y values)."""
    if obj is None:
        return []
    if isinstance(obj, dict):
        return [v for key in sorted(obj, key=str) for v in _flatten_numbers(obj[key])]
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [v for item in obj for v in _flatten_numbers(item)]
    try:
        v = float(obj)
    except (TypeError, ValueError):
        return []
    return [v] if np.isfinite(v) else []


def lane_lines_world(meta: dict | None, recording, y: float | None = None) -> list[float]:
    """World-frame y of the lane lines of `recording` ([] when the meta has none).

    meta["lane_markings"][str(recording)] is a flat list of y values, or a dict of such
    lists (highD: {"upper": [...], "lower": [...]}, one per carriageway, each in its own
    direction-normalised world frame). For a dict and a target at world `y`, only the
    group whose lines span `y` is used (the nearest group if none does): the other
    carriageway's lines live in a mirrored frame and would be drawn in the wrong place.
    Without `y`, every group's lines are returned.
    """
    markings = (meta or {}).get("lane_markings") or {}
    if not isinstance(markings, dict):
        return []
    entry = markings.get(str(int(recording)), markings.get(int(recording)))
    if isinstance(entry, dict) and y is not None:
        groups = [g for g in (_flatten_numbers(v) for _, v in sorted(entry.items(),
                                                                    key=lambda kv: str(kv[0])))
                  if g]
        if groups:
            def distance(g):
                return max(min(g) - y, y - max(g), 0.0)

            entry = min(groups, key=distance)
    return sorted(set(_flatten_numbers(entry)))


def world_to_target(points: np.ndarray, origin, theta: float) -> np.ndarray:
    """(..., 2) world x, y -> (..., 2) target-frame (right, forward)."""
    d = np.asarray(points, np.float64) - np.asarray(origin, np.float64)
    c, s = np.cos(float(theta)), np.sin(float(theta))
    return np.stack([d[..., 0] * s - d[..., 1] * c, d[..., 0] * c + d[..., 1] * s], -1)


def _rectangle(centre, heading: float, length: float, width: float) -> np.ndarray:
    """(5, 2) closed outline of an agent in the target frame."""
    fwd = np.array([-np.sin(heading), np.cos(heading)])
    right = np.array([fwd[1], -fwd[0]])
    hl, hw = length / 2, width / 2
    corners = [hl * fwd + hw * right, hl * fwd - hw * right, -hl * fwd - hw * right,
               -hl * fwd + hw * right]
    corners.append(corners[0])
    return np.asarray(centre, np.float64) + np.asarray(corners)


def _masked(xy: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """NaN where invalid, so lines break at masked steps and nothing is drawn there."""
    out = np.asarray(xy, np.float64).copy()
    out[~np.asarray(valid, bool)] = np.nan
    return out


def plot_window(window: dict[str, Any], meta: dict | None = None, ax=None, *,
                lanes: bool = True, title: bool = True, legend: bool = True):
    """Draw one window (a dict of per-window arrays, window_schema fields) on `ax`.

    meta: the prepared directory's meta.json (for lane lines); None draws no lanes.
    Returns the axes.
    """
    # deferred: matplotlib costs ~0.5 s at import and only drawing needs it
    from matplotlib.lines import Line2D

    if ax is None:
        # deferred: pyplot only where no axes were passed in
        import matplotlib.pyplot as plt

        _, ax = plt.subplots(figsize=(5, 9))
    hist = np.asarray(window["hist"], np.float64)
    hist_valid = np.asarray(window["hist_valid"], bool)
    agent_valid = np.asarray(window["agent_valid"], bool)
    agent_type = np.asarray(window["agent_type"])
    agent_size = np.asarray(window["agent_size"], np.float64)
    fut = np.asarray(window["fut"], np.float64)
    fut_valid = np.asarray(window["fut_valid"], bool)
    num_agents = hist.shape[0]

    # Extent of everything drawn, for the lane lines and the limits.
    pts = [hist[..., :2][hist_valid & agent_valid[:, None]], fut[fut_valid], np.zeros((1, 2))]
    pts = np.concatenate([p.reshape(-1, 2) for p in pts])
    lo, hi = pts.min(0) - 8.0, pts.max(0) + 8.0
    lo[0], hi[0] = min(lo[0], -10.0), max(hi[0], 10.0)

    if lanes and "recording" in window:
        origin = np.asarray(window["origin"], np.float64)
        ys = lane_lines_world(meta, np.asarray(window["recording"]).item(), y=origin[1])
        if ys:
            theta = float(np.asarray(window["theta"]))
            # Each line runs along world x; span the view's diagonal around the target.
            reach = float(np.hypot(*(hi - lo))) + 50.0
            xs = origin[0] + np.array([-reach, reach])
            for y in ys:
                seg = world_to_target(np.stack([xs, np.full(2, y)], -1), origin, theta)
                # add_artist keeps the (long) lines out of the data limits: lanes are
                # clipped to the view, they do not set it.
                ax.add_artist(Line2D(seg[:, 0], seg[:, 1], color="0.6", lw=0.8, zorder=0))

    drawn_types: set[AgentType] = set()
    for a in range(num_agents):
        if not agent_valid[a]:
            continue
        kind = _agent_type(agent_type[a])
        target = a == 0
        colour = TARGET_COLOUR if target else TYPE_COLOURS[kind]
        if not target:
            drawn_types.add(kind)
        v = hist_valid[a]
        xy = _masked(hist[a, :, :2], v)
        ax.plot(xy[:, 0], xy[:, 1], "-", color=colour, lw=1.4 if target else 1.0, alpha=0.8,
                zorder=2)
        ax.plot(xy[:, 0], xy[:, 1], ".", color=colour, ms=3.5 if target else 2.5, zorder=3)
        if not v[-1]:
            continue  # no state at t0 to draw a box from
        length, width = agent_size[a]
        if length <= 0 or width <= 0:
            length, width = DEFAULT_SIZE[kind]
        box = _rectangle(hist[a, -1, :2], hist[a, -1, 2], length, width)
        ax.fill(box[:, 0], box[:, 1], color=colour, alpha=0.55 if target else 0.35, zorder=4,
                lw=0)
        ax.plot(box[:, 0], box[:, 1], "-", color="black" if target else colour,
                lw=1.6 if target else 0.8, zorder=5)

    fxy = _masked(fut, fut_valid)
    if fut_valid.any():
        start = hist[0, -1, :2] if hist_valid[0, -1] else np.zeros(2)
        line = np.concatenate([start[None], fxy])
        ax.plot(line[:, 0], line[:, 1], "--", color=TARGET_COLOUR, lw=1.4, zorder=6)
        ax.plot(fxy[:, 0], fxy[:, 1], "x", color=TARGET_COLOUR, ms=3, zorder=6)

    # The view: everything drawn plus margins, widened along one axis to equal scale.
    ax.plot([lo[0], hi[0]], [lo[1], hi[1]], alpha=0.0)
    ax.margins(0.0)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x: right of target (m)")
    ax.set_ylabel("y: forward (m)")
    ax.grid(True, lw=0.3, alpha=0.5)

    if legend:
        handles = [Line2D([], [], color=TARGET_COLOUR, lw=1.4, marker=".", label="target"),
                   Line2D([], [], color=TARGET_COLOUR, lw=1.4, ls="--", label="true future")]
        handles += [Line2D([], [], color=TYPE_COLOURS[k], lw=1.0, marker=".",
                           label=k.name.lower()) for k in sorted(drawn_types)]
        ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.8)
    if title:
        ax.set_title(window_title(window, meta), fontsize=8)
    return ax


def window_title(window: dict[str, Any], meta: dict | None = None) -> str:
    def get(k, default=None):
        return np.asarray(window[k]).item() if k in window else default

    src = (meta or {}).get("source", "")
    line1 = (f"{src + ' ' if src else ''}rec {get('recording')}  agent {get('agent_id')}  "
             f"frame {get('frame')}  t0 {get('t0', float('nan')):.1f} s")
    split = get("split")
    split_name = f"  [{_name(tasks_lib.SPLITS, split)}]" if split is not None else ""
    line2 = (f"lat: {_name(tasks_lib.LATERAL, get('lat', -1))}   "
             f"lon: {_name(tasks_lib.LONGITUDINAL, get('lon', -1))}{split_name}   "
             f"agents {int(np.sum(window['agent_valid']))}")
    return f"{line1}\n{line2}"


def save_window_png(window: dict[str, Any], meta: dict | None, path: str | os.PathLike, *,
                    dpi: int = 120, figsize: tuple[float, float] = (5.0, 9.0)) -> Path:
    """Draw the window and write the PNG atomically; returns the path."""
    # deferred: matplotlib only when a PNG is drawn
    from matplotlib.figure import Figure

    # A bare Figure renders with Agg whatever backend pyplot uses (a notebook's stays).
    fig = Figure(figsize=figsize, dpi=dpi)
    ax = fig.add_subplot(1, 1, 1)
    plot_window(window, meta, ax)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path


def load_window(data_dir: str | os.PathLike, split: str, index: int) -> dict[str, np.ndarray]:
    """Window `index` (0-based row of DIR/windows/{split}/) as per-window arrays."""
    arrays = store.load_split(data_dir, split)
    n = len(next(iter(arrays.values()))) if arrays else 0
    if not 0 <= int(index) < n:
        ids = f"valid ids 0..{n - 1}" if n else "no windows at all"
        raise IndexError(f"window {index} is out of range: split {split!r} of {data_dir} "
                         f"has {n} windows ({ids})")
    return {k: v[int(index)] for k, v in arrays.items()}


def find_window(data_dir: str | os.PathLike, split: str, *, agent: int, frame: int,
                recording: int | None = None) -> int:
    """Index of the window whose target is `agent` at source frame `frame`."""
    arrays = store.load_split(data_dir, split)
    hit = (arrays["agent_id"] == agent) & (arrays["frame"] == frame)
    if recording is not None:
        hit &= arrays["recording"] == recording
    idx = np.flatnonzero(hit)
    where = f"agent {agent} at frame {frame}" + (
        f" in recording {recording}" if recording is not None else "")
    if len(idx) == 0:
        near = arrays["frame"][arrays["agent_id"] == agent]
        hint = (f"; that agent has windows at frames {int(near.min())}..{int(near.max())}"
                if len(near) else "; no window has that agent as target")
        raise LookupError(f"split {split!r} of {data_dir} has no window for {where}{hint}")
    if len(idx) > 1:
        recs = sorted(set(arrays["recording"][idx].tolist()))
        raise LookupError(f"{len(idx)} windows match {where} (recordings {recs}); "
                          f"give --recording")
    return int(idx[0])


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        description="Write a PNG of one prepared window (see the module docstring).")
    p.add_argument("--data", required=True, help="prepared windows directory")
    p.add_argument("--split", default="test", choices=tasks_lib.SPLITS)
    p.add_argument("--window", type=int, help="0-based index of the window in the split")
    p.add_argument("--agent", type=int, help="target agent id (with --frame)")
    p.add_argument("--frame", type=int, help="source frame number at t0 (with --agent)")
    p.add_argument("--recording", type=int, help="recording id, where --agent is ambiguous")
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--dpi", type=int, default=120)
    args = p.parse_args(argv)
    # deferred: the CLI picks the Agg backend before pyplot loads
    import matplotlib

    matplotlib.use("Agg")

    if (args.window is None) == (args.agent is None):
        p.error("give either --window ID or --agent A --frame F")
    if args.agent is not None and args.frame is None:
        p.error("--agent needs --frame")
    try:
        meta = store.load_meta(args.data)
        index = args.window
        if index is None:
            index = find_window(args.data, args.split, agent=args.agent, frame=args.frame,
                                recording=args.recording)
        window = load_window(args.data, args.split, index)
        path = save_window_png(window, meta, args.out, dpi=args.dpi)
    except (FileNotFoundError, LookupError) as e:
        msg = e.args[0] if isinstance(e, LookupError) and e.args else e
        print(f"show: error: {msg}", file=sys.stderr)
        raise SystemExit(2) from None
    print(f"{path}  (split {args.split}, window {index})")


if __name__ == "__main__":
    main()
