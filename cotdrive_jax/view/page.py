"""What one window looks like: the payload (plain data) and the Bokeh layout it fills.

`window_payload(...)` turns one window (plus, where given, the model's modes and the
text records) into plain columns per glyph and HTML for the panels; the server puts it
into the layout's ColumnDataSources from Python, the static page from JavaScript, so
both draw the same thing. The scene is drawn as seen from above with the target driving
to the right: the plot's x is the target frame's forward y, its y the target's left
(-x). Geometry (lane lines, boxes, default sizes) comes from data/show.py.
"""

from __future__ import annotations

import html
from typing import Any

import numpy as np
from bokeh.layouts import column, row
from bokeh.models import (
    Button,
    ColumnDataSource,
    Div,
    HoverTool,
    LabelSet,
    NumericInput,
    Range1d,
    Select,
    TextInput,
)
from bokeh.plotting import figure

from cotdrive_jax.data import tasks as tasks_lib
from cotdrive_jax.data.show import (
    DEFAULT_SIZE,
    _agent_type,
    _rectangle,
    lane_lines_world,
    world_to_target,
)
from cotdrive_jax.data.tracks import AgentType
from cotdrive_jax.text.dialogue import STEPS, annotation_future
from cotdrive_jax.view.data import AGENT_TYPES, ANY, horizons_s

TAB = {"blue": "#1f77b4", "orange": "#ff7f0e", "green": "#2ca02c", "red": "#d62728",
       "purple": "#9467bd", "gray": "#7f7f7f", "olive": "#bcbd22", "pink": "#e377c2",
       "cyan": "#17becf"}
TYPE_COLOURS = {AgentType.UNKNOWN: TAB["gray"], AgentType.CAR: TAB["blue"],
                AgentType.TRUCK: TAB["orange"], AgentType.BUS: TAB["purple"],
                AgentType.MOTORCYCLE: TAB["olive"], AgentType.BICYCLE: TAB["green"],
                AgentType.PEDESTRIAN: TAB["pink"]}
TARGET = TAB["red"]
MODE_COLOUR, BEST_COLOUR = "#6a3d9a", TAB["orange"]
FRAME_W, FRAME_H = 860, 320  # plot frame in pixels
MAX_STRETCH = 5.0  # highway: the lateral axis drawn at most this many times the forward
SOURCES = ("lanes", "boxes", "hist", "hist_pts", "fut", "fut_pts", "modes", "best", "cv",
           "teacher_pts", "student_pts")
_EMPTY = {"lanes": ("xs", "ys"), "boxes": ("xs", "ys", "fill", "line", "alpha", "label"),
          "hist": ("xs", "ys", "color", "width", "label"),
          "hist_pts": ("x", "y", "color"), "fut": ("xs", "ys"), "fut_pts": ("x", "y"),
          "modes": ("xs", "ys", "width", "alpha", "label"), "best": ("xs", "ys", "label"),
          "cv": ("xs", "ys"), "teacher_pts": ("x", "y", "label"),
          "student_pts": ("x", "y", "label")}


def _plot_xy(xy: np.ndarray) -> tuple[list[float], list[float]]:
    """Target frame (right, forward) -> plot (forward, left) coordinate lists."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    return xy[:, 1].round(3).tolist(), (-xy[:, 0]).round(3).tolist()


def _runs(xy: np.ndarray, valid: np.ndarray) -> list[np.ndarray]:
    """Contiguous valid stretches of a polyline (masked steps are never drawn)."""
    out, start = [], None
    for t, ok in enumerate(list(valid) + [False]):
        if ok and start is None:
            start = t
        elif not ok and start is not None:
            out.append(xy[start:t])
            start = None
    return out


def _empty() -> dict[str, dict[str, list]]:
    return {name: {c: [] for c in _EMPTY[name]} for name in SOURCES}


def _future_points(rec: dict | None) -> list[tuple[float, float, float]]:
    if not rec or not rec.get("annotation"):
        return []
    try:
        return annotation_future(rec["annotation"])
    except ValueError:  # a student's unparsed answer: its text is still shown
        return []


def window_payload(window: dict[str, np.ndarray], *, split: str, index: int,
                   meta: dict, task: tasks_lib.TaskSpec, total: int,
                   cv: np.ndarray | None = None, errors: dict | None = None,
                   modes: dict | None = None, teacher: dict | None = None,
                   student: dict | None = None, notes: tuple[str, ...] = ()) -> dict[str, Any]:
    """Plain data for one window: {"sources": {name: columns}, "range", "info", "text",
    "id", "split"}. `cv`: the constant-velocity future (T, 2); `errors`: {"cv", and with
    a model "model"}: data.window_errors of this one window; `modes`: {"traj" (M, T, >=2),
    "prob" (M,), "names"} or None; `teacher` / `student`: text records (or None)."""
    src = _empty()
    hist = np.asarray(window["hist"], np.float64)
    hv = np.asarray(window["hist_valid"], bool) & np.asarray(window["agent_valid"],
                                                             bool)[:, None]
    fut, fv = np.asarray(window["fut"], np.float64), np.asarray(window["fut_valid"], bool)
    extent = [np.zeros((1, 2)), hist[..., :2][hv], fut[fv]]

    for a in range(hist.shape[0]):
        if not hv[a].any():
            continue
        kind = _agent_type(window["agent_type"][a])
        colour = TARGET if a == 0 else TYPE_COLOURS[kind]
        label = "target" if a == 0 else f"{kind.name.lower()} (neighbour {a})"
        for part in _runs(hist[a, :, :2], hv[a]):
            xs, ys = _plot_xy(part)
            src["hist"]["xs"].append(xs)
            src["hist"]["ys"].append(ys)
            src["hist"]["color"].append(colour)
            src["hist"]["width"].append(2.5 if a == 0 else 1.5)
            src["hist"]["label"].append(label)
        xs, ys = _plot_xy(hist[a, hv[a], :2])
        src["hist_pts"]["x"] += xs
        src["hist_pts"]["y"] += ys
        src["hist_pts"]["color"] += [colour] * len(xs)
        if hv[a, -1]:
            length, width = np.asarray(window["agent_size"][a], np.float64)
            if length <= 0 or width <= 0:
                length, width = DEFAULT_SIZE[kind]
            box = _rectangle(hist[a, -1, :2], hist[a, -1, 2], length, width)
            xs, ys = _plot_xy(box)
            src["boxes"]["xs"].append(xs)
            src["boxes"]["ys"].append(ys)
            src["boxes"]["fill"].append(colour)
            src["boxes"]["line"].append("black" if a == 0 else colour)
            src["boxes"]["alpha"].append(0.6 if a == 0 else 0.35)
            src["boxes"]["label"].append(f"{label}: {length:.1f} x {width:.1f} m")

    if fv.any():
        start = hist[0, -1, :2] if hv[0, -1] else np.zeros(2)
        xs, ys = _plot_xy(np.concatenate([start[None], fut[fv]]))
        src["fut"] = {"xs": [xs], "ys": [ys]}
        src["fut_pts"]["x"], src["fut_pts"]["y"] = _plot_xy(fut[fv])

    for name, rec in (("teacher_pts", teacher), ("student_pts", student)):
        pts = _future_points(rec)
        if pts:
            xy = np.asarray([(x, y) for _, x, y in pts])
            src[name]["x"], src[name]["y"] = _plot_xy(xy)
            src[name]["label"] = [f"{h:g}s" for h, _, _ in pts]
            extent.append(xy)

    if modes is not None:
        traj, prob = np.asarray(modes["traj"], np.float64), np.asarray(modes["prob"])
        best = int(np.argmax(prob))
        for m in np.argsort(prob):  # most probable drawn last (on top)
            line = np.concatenate([np.zeros((1, 2)), traj[m, :, :2]])
            xs, ys = _plot_xy(line)
            p = float(prob[m])
            src["modes"]["xs"].append(xs)
            src["modes"]["ys"].append(ys)
            src["modes"]["width"].append(round(1.0 + 6.0 * p, 2))
            src["modes"]["alpha"].append(round(0.25 + 0.75 * p, 3))
            src["modes"]["label"].append(f"{modes['names'][m]} p={p:.2f}")
            if m == best:
                src["best"] = {"xs": [xs], "ys": [ys],
                               "label": [f"most probable: {modes['names'][m]} p={p:.2f}"]}
        extent.append(traj[best, :, :2])
    if cv is not None:
        line = np.concatenate([np.zeros((1, 2)), np.asarray(cv, np.float64)])
        xs, ys = _plot_xy(line)
        src["cv"] = {"xs": [xs], "ys": [ys]}
        extent.append(line)

    pts = np.concatenate([np.asarray(e, np.float64).reshape(-1, 2) for e in extent])
    fwd_lo, fwd_hi = pts[:, 1].min() - 10.0, pts[:, 1].max() + 10.0
    left_lo, left_hi = (-pts[:, 0]).min() - 6.0, (-pts[:, 0]).max() + 6.0
    # Equal metres per pixel (urban), or on a highway (150 m ahead, a few lanes wide) the
    # lateral axis stretched up to MAX_STRETCH times; the narrower axis is widened.
    sx, sy = (fwd_hi - fwd_lo) / FRAME_W, max(left_hi - left_lo, 16.0) / FRAME_H
    stretch = max(1.0, min(sx / sy, MAX_STRETCH)) if task.highway else 1.0
    sx, sy = max(sx, sy * stretch), max(sy, sx / stretch)
    cx, cy = (fwd_lo + fwd_hi) / 2, (left_lo + left_hi) / 2
    rng = [cx - sx * FRAME_W / 2, cx + sx * FRAME_W / 2,
           cy - sy * FRAME_H / 2, cy + sy * FRAME_H / 2]

    if "recording" in window:
        origin = np.asarray(window["origin"], np.float64)
        theta = float(np.asarray(window["theta"]))
        reach = float(np.hypot(rng[1] - rng[0], rng[3] - rng[2])) + 50.0
        for y in lane_lines_world(meta, np.asarray(window["recording"]).item(), y=origin[1]):
            seg = world_to_target(np.stack([origin[0] + np.array([-reach, reach]),
                                            np.full(2, y)], -1), origin, theta)
            xs, ys = _plot_xy(seg)
            src["lanes"]["xs"].append(xs)
            src["lanes"]["ys"].append(ys)

    return {"id": int(index), "split": split, "sources": src,
            "range": [round(v, 3) for v in rng],
            "info": info_html(window, split=split, index=index, meta=meta, task=task,
                              total=total, modes=modes, errors=errors,
                              notes=(*notes, f"lateral axis stretched x{stretch:.1f}")
                              if stretch > 1.05 else notes),
            "text": text_html(teacher, student)}


def _item(window, key, default=None):
    return np.asarray(window[key]).item() if key in window else default


def info_html(window, *, split, index, meta, task, total, modes, errors, notes) -> str:
    def name(names, i):
        i = int(i)
        return names[i] if 0 <= i < len(names) else f"?{i}"

    e = html.escape
    lat = name(tasks_lib.LATERAL, _item(window, "lat", -1))
    lon = name(tasks_lib.LONGITUDINAL, _item(window, "lon", -1))
    kind = _agent_type(window["agent_type"][0]).name.lower()
    rows = [("window", f"{split} {index} of {total:,}"),
            ("source", f"{meta.get('source', '?')} ({task.name})"),
            ("recording", _item(window, "recording")), ("agent", _item(window, "agent_id")),
            ("frame", _item(window, "frame")), ("t0", f"{_item(window, 't0', 0.0):.2f} s"),
            ("target", kind), ("agents", int(np.sum(window["agent_valid"]))),
            ("lateral", lat), ("longitudinal", lon)]
    out = ["<style>.view-ids th,.view-errors th{text-align:right;padding:1px 6px}"
           ".view-ids td,.view-errors td{padding:1px 6px}.view-errors td{text-align:right}"
           "</style>", '<table class="view-ids">'] + [
        f'<tr><th>{e(str(k))}</th><td class="view-{e(str(k))}">{e(str(v))}</td></tr>'
        for k, v in rows] + ["</table>"]
    if errors:
        hs = horizons_s(task)
        head = "".join(f"<th>{h:g} s</th>" for h in hs) if task.highway else ""
        out.append(f'<table class="view-errors"><tr><th>error (m)</th>{head}'
                   f'<th>ADE</th><th>FDE</th></tr>')
        for label, key in (("model", "model"), ("const. vel.", "cv")):
            if key not in errors:
                continue
            err = errors[key]
            cells = "".join(f"<td>{_num(v)}</td>" for v in err["at_h"][0]) \
                if task.highway else ""
            out.append(f"<tr><th>{label}</th>{cells}<td>{_num(err['ade'][0])}</td>"
                       f"<td>{_num(err['fde'][0])}</td></tr>")
        out.append("</table>")
        if task.highway:
            out.append("<small>per horizon: this window's displacement error, i.e. its "
                       "RMSE there</small>")
    if modes is not None:
        order = np.argsort(-np.asarray(modes["prob"]))
        out.append('<ol class="view-modes">' + "".join(
            f"<li>{e(modes['names'][m])}: p={float(modes['prob'][m]):.2f}</li>"
            for m in order[:6]) + "</ol>")
    for n in notes:
        out.append(f'<p class="view-note">{e(n)}</p>')
    return "\n".join(out)


def _num(v) -> str:
    v = float(v)
    return "-" if not np.isfinite(v) else f"{v:.2f}"


def text_html(teacher: dict | None, student: dict | None) -> str:
    e = html.escape
    if teacher is None and student is None:
        return '<div class="view-text"><i>no text dataset given, or no record for this ' \
               'window</i></div>'
    cols = []
    if teacher is not None:
        parts = [f"<h3>Teacher ({e(str(teacher.get('teacher', '?')))})</h3>"]
        steps = teacher.get("steps") or {}
        for i, step in enumerate(STEPS, 1):
            if step in steps:
                parts.append(f"<details open><summary>turn {i}: {e(step)}</summary>"
                             f"<pre>{e(steps[step])}</pre></details>")
        if not steps:
            parts.append("<p><i>single-turn annotation (no chain of thought)</i></p>")
        parts.append(f'<h4>Final annotation</h4><pre class="view-annotation">'
                     f'{e(teacher.get("annotation", ""))}</pre>')
        if teacher.get("prompt"):
            parts.append(f"<details><summary>the student's prompt (scene facts)</summary>"
                         f"<pre>{e(teacher['prompt'])}</pre></details>")
        cols.append(f'<div class="view-teacher">{"".join(parts)}</div>')
    else:
        cols.append('<div class="view-teacher"><i>no teacher record for this window</i></div>')
    if student is not None:
        flag = "" if student.get("parsed", True) else " <b>(does not parse)</b>"
        cols.append(f'<div class="view-student"><h3>Student '
                    f'({e(str(student.get("teacher", "?")))}){flag}</h3>'
                    f'<pre class="view-annotation">{e(student.get("annotation", ""))}'
                    f'</pre></div>')
    return ('<style>.view-text pre{white-space:pre-wrap;font-size:12px;margin:2px 0 8px}'
            '</style><div class="view-text" style="display:flex;gap:24px;'
            'align-items:flex-start">'
            + "".join(f'<div style="flex:1;min-width:0">{c}</div>' for c in cols) + "</div>")


# ----------------------------------------------------------------------------- layout
class Layout:
    """The Bokeh models of the page; `show(payload)` fills them (server side)."""

    def __init__(self, *, splits: list[str], split: str, static: bool = False):
        self.sources = {name: ColumnDataSource(data=cols, name=f"src_{name}")
                        for name, cols in _empty().items()}
        self.x_range, self.y_range = Range1d(-50, 150), Range1d(-30, 30)
        p = figure(frame_width=FRAME_W, frame_height=FRAME_H, x_range=self.x_range,
                   y_range=self.y_range, tools="pan,wheel_zoom,box_zoom,reset,save",
                   active_scroll="wheel_zoom", name="scene",
                   x_axis_label="forward of target at t0 (m)",
                   y_axis_label="left of target (m)", output_backend="canvas")
        s = self.sources
        p.multi_line("xs", "ys", source=s["lanes"], color="#999999", line_width=1,
                     line_dash="dashed", legend_label="lane lines")
        p.multi_line("xs", "ys", source=s["modes"], color=MODE_COLOUR, line_width="width",
                     line_alpha="alpha", legend_label="predicted modes", name="modes")
        p.multi_line("xs", "ys", source=s["cv"], color="#444444", line_width=1.5,
                     line_dash=[6, 4], legend_label="constant velocity", name="cv")
        p.multi_line("xs", "ys", source=s["best"], color=BEST_COLOUR, line_width=4,
                     legend_label="most probable mode", name="best")
        p.multi_line("xs", "ys", source=s["hist"], color="color", line_width="width",
                     legend_label="history", name="hist")
        p.scatter("x", "y", source=s["hist_pts"], color="color", size=3)
        boxes = p.patches("xs", "ys", source=s["boxes"], fill_color="fill",
                          line_color="line", fill_alpha="alpha", line_width=1.2,
                          name="boxes")
        p.multi_line("xs", "ys", source=s["fut"], color=TARGET, line_width=2,
                     line_dash="dashed", legend_label="true future", name="fut")
        p.scatter("x", "y", source=s["fut_pts"], color=TARGET, marker="x", size=7)
        p.scatter("x", "y", source=s["teacher_pts"], color=TAB["green"], marker="diamond",
                  size=13, legend_label="teacher Future:", name="teacher_pts")
        p.scatter("x", "y", source=s["student_pts"], color=TAB["cyan"], marker="triangle",
                  size=12, legend_label="student Future:", name="student_pts")
        p.add_layout(LabelSet(x="x", y="y", text="label", source=s["teacher_pts"],
                              x_offset=6, y_offset=4, text_font_size="9pt",
                              text_color=TAB["green"]))
        p.add_tools(HoverTool(renderers=[boxes], tooltips=[("agent", "@label")]))
        p.add_layout(p.legend[0], "right")
        p.legend.click_policy = "hide"
        p.legend.label_text_font_size = "8pt"
        p.legend.background_fill_alpha = 0.7
        self.figure = p
        self.info = Div(text="", width=380, name="info", css_classes=["view-info"])
        self.text = Div(text="", width=FRAME_W + 560, name="text", css_classes=["view-text"])
        self.status = Div(text="", width=700, name="status", css_classes=["view-status"])
        self.link = Div(text="", visible=False, name="link")
        self.split = Select(title="split", value=split, options=splits, width=90,
                            css_classes=["view-split"], disabled=static)
        self.prev = Button(label="◀ previous", width=100, css_classes=["view-prev"])
        self.next = Button(label="next ▶", width=100, css_classes=["view-next"])
        self.window_id = TextInput(title="window id", value="0", width=110,
                                   css_classes=["view-id"])
        self.lat = Select(title="lateral", value=ANY, options=[ANY, *tasks_lib.LATERAL],
                          width=100, css_classes=["view-lat"], disabled=static)
        self.lon = Select(title="longitudinal", value=ANY,
                          options=[ANY, *tasks_lib.LONGITUDINAL], width=110,
                          css_classes=["view-lon"], disabled=static)
        self.agent = Select(title="target type", value=ANY, options=[ANY, *AGENT_TYPES],
                            width=110, css_classes=["view-agent"], disabled=static)
        self.worst = NumericInput(title="worst N by error (0: off)", value=0, low=0,
                                  width=150, css_classes=["view-worst"], disabled=static)
        controls = row(self.split, self.prev, self.window_id, self.next, self.lat, self.lon,
                       self.agent, self.worst)
        self.root = column(controls, self.status, row(self.figure, self.info), self.text,
                           self.link)

    def show(self, payload: dict) -> None:
        for name, src in self.sources.items():
            src.data = payload["sources"][name]
        r = payload["range"]
        self.x_range.update(start=r[0], end=r[1])
        self.y_range.update(start=r[2], end=r[3])
        self.info.text = payload["info"]
        self.text.text = payload["text"]
        self.window_id.value = str(payload["id"])
