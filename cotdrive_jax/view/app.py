"""The viewer's sessions: browsing state, the Bokeh server, the static page.

`Viewer` holds what every session shares (window stores per split, text indices, the
model handle); `Session` is one browser tab's state (split, filters, the selection,
the current window) wired to a `page.Layout`. The URL's query (?split=test&id=12&lat=left
&lon=any&agent=any&worst=0) names the view: a session starts from it and rewrites it
(history.replaceState) on every move, so the address bar is always a shareable link.
`write_static(...)` embeds the payloads of a few windows in one self-contained HTML file
(inline Bokeh resources, previous / next / jump in JavaScript, #window=ID in the URL).
"""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path
from urllib.parse import urlencode

import numpy as np
from bokeh.document import Document
from bokeh.embed import file_html
from bokeh.events import DocumentReady
from bokeh.models import ColumnDataSource, CustomJS
from bokeh.resources import INLINE
from bokeh.server.server import Server

from cotdrive_jax.view import data as view_data
from cotdrive_jax.view.data import ANY, TextIndex, ViewError, WindowStore
from cotdrive_jax.view.model import ModelHandle
from cotdrive_jax.view.page import Layout, window_payload

log = logging.getLogger(__name__)
ERROR_SAMPLE = 2048  # "worst N" ranks at most this many windows (spread over the filter)


class ModelSlot:
    """The workdir's model, built in a background thread (importing jax and restoring
    take seconds): `ready`, then `handle` (model.ModelHandle) or `error` (one line)."""

    def __init__(self, workdir: str | Path, config: dict, *, text=None,
                 background: bool = True, warm: WindowStore | None = None):
        self.workdir, self.config, self.text = Path(workdir), config, text
        self.warm = warm
        self.handle = None
        self.error: str | None = None
        self._done = threading.Event()
        if background:
            threading.Thread(target=self._load, name="view-model", daemon=True).start()
        else:
            self._load()

    def _load(self) -> None:
        try:

            handle = ModelHandle(self.workdir, self.config, text=self.text)
            if self.warm is not None and len(self.warm):
                handle.predict(self.warm, [0])  # compile here, not in the page's thread
            self.handle = handle
        except Exception as e:  # shown on the page; the scene works without the model
            log.exception("restoring %s", self.workdir)
            self.error = f"--workdir {self.workdir}: cannot restore the model ({e})"
        finally:
            self._done.set()

    @property
    def ready(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._done.wait(timeout)


class Viewer:
    def __init__(self, windows: str | Path, split: str, *, text: str | Path | None = None,
                 student: str | Path | None = None, workdir: str | Path | None = None,
                 error_sample: int = ERROR_SAMPLE, background: bool = True):
        self.root = Path(windows)
        self.split = split
        first = WindowStore(self.root, split)
        self.splits = first.splits
        self._stores = {split: first}
        self.text, self.student = text, student
        self._texts: dict[tuple[str, str], TextIndex | None] = {}
        for flag, folder in (("--text", text), ("--student", student)):
            if folder is not None:  # checked now: a wrong folder stops before any page
                self._texts[(flag, split)] = TextIndex(folder, split, first, flag=flag)
        self.error_sample = int(error_sample)
        self._errors: dict[tuple, np.ndarray] = {}
        self.model = None
        if workdir is not None:
            config = view_data.check_workdir(workdir, first)
            self.model = ModelSlot(workdir, config, text=text, background=background,
                                   warm=first)

    def store(self, split: str) -> WindowStore:
        if split not in self._stores:
            self._stores[split] = WindowStore(self.root, split)
        return self._stores[split]

    def text_index(self, flag: str, split: str) -> TextIndex | None:
        folder = self.text if flag == "--text" else self.student
        if folder is None:
            return None
        if (flag, split) not in self._texts:
            self._texts[(flag, split)] = TextIndex(folder, split, self.store(split),
                                                   flag=flag)
        return self._texts[(flag, split)]

    def model_ready(self) -> bool:
        return self.model is not None and self.model.ready and self.model.error is None

    def errors(self, split: str, idx: np.ndarray) -> tuple[np.ndarray, str]:
        """Per-window ADE of `idx` for ranking, and what it is ("model" / "const. vel.")."""
        use_model = self.model_ready()
        key = (split, use_model, hash(idx.tobytes()))
        if key not in self._errors:
            st = self.store(split)
            self._errors[key] = (self.model.handle.sample_errors(st, idx) if use_model
                                 else view_data.cv_errors(st, idx))
        return self._errors[key], "model" if use_model else "constant velocity"

    def payload(self, split: str, index: int) -> dict:
        st = self.store(split)
        win = st.window(index)
        steps = view_data.horizon_steps(st.task)
        rows = {k: v[None] for k, v in win.items()}
        cv = view_data.cv_prediction(rows, st.task)
        errors = {"cv": view_data.window_errors(cv, rows["fut"], rows["fut_valid"], steps)}
        modes, notes = None, []
        if self.model is not None:
            if not self.model.ready:
                notes.append("model loading ... (the modes appear when it is ready)")
            elif self.model.error:
                notes.append(self.model.error)
            else:
                handle = self.model.handle
                traj, prob = handle.predict(st, [index], rows)
                best = traj[0, int(prob[0].argmax()), :, :2]
                errors["model"] = view_data.window_errors(best[None], rows["fut"],
                                                          rows["fut_valid"], steps)
                modes = {"traj": traj[0], "prob": prob[0],
                         "names": handle.mode_names(traj.shape[1])}
                notes.append(f"model: {handle.workdir} ({handle.info.get('checkpoint')}"
                             f" checkpoint, step {handle.info.get('step')}); {handle.note}")
        texts = {}
        for flag in ("--text", "--student"):
            ti = self.text_index(flag, split)
            texts[flag] = None if ti is None else ti.get(index)
            if ti is not None and not ti.available:
                notes.append(f"{flag} {ti.folder}: no {split}.jsonl")
        return window_payload(win, split=split, index=index, meta=st.meta, task=st.task,
                              total=st.n, cv=cv[0], errors=errors, modes=modes,
                              teacher=texts["--text"], student=texts["--student"],
                              notes=tuple(notes))


def _arg(args: dict, key: str, default: str) -> str:
    v = args.get(key)
    if not v:
        return default
    v = v[0]
    return v.decode() if isinstance(v, bytes) else str(v)


class Session:
    """One tab: state + callbacks. `query` is the URL's arguments (lists of bytes)."""

    def __init__(self, viewer: Viewer, doc, query: dict):
        self.v, self.doc = viewer, doc
        split = _arg(query, "split", viewer.split)
        self.split = split if split in viewer.splits else viewer.split
        self.layout = lay = Layout(splits=viewer.splits, split=self.split)
        self.filters = {"lat": _arg(query, "lat", ANY), "lon": _arg(query, "lon", ANY),
                        "agent": _arg(query, "agent", ANY)}
        try:
            self.worst = max(0, int(_arg(query, "worst", "0")))
        except ValueError:
            self.worst = 0
        for widget, key in ((lay.lat, "lat"), (lay.lon, "lon"), (lay.agent, "agent")):
            if self.filters[key] not in widget.options:
                self.filters[key] = ANY
            widget.value = self.filters[key]
        lay.worst.value = self.worst
        self.selection: np.ndarray | None = None
        self.ranked = ""
        self._apply_filters()
        try:
            start = int(_arg(query, "id", "-1"))
        except ValueError:
            start = -1
        if not 0 <= start < len(self.store):
            start = int(self.selection[0]) if self.selection is not None and \
                len(self.selection) else 0
        self.current = start
        lay.link.js_on_change("text", CustomJS(
            code="window.history.replaceState(null, '', cb_obj.text)"))
        lay.prev.on_click(lambda: self.step(-1))
        lay.next.on_click(lambda: self.step(+1))
        lay.window_id.on_change("value", self._on_id)
        lay.split.on_change("value", self._on_split)
        for widget, key in ((lay.lat, "lat"), (lay.lon, "lon"), (lay.agent, "agent")):
            widget.on_change("value", lambda _a, _o, new, key=key: self._on_filter(key, new))
        lay.worst.on_change("value", lambda _a, _o, new: self._on_worst(new))
        doc.add_root(lay.root)
        doc.title = "cotdrive_jax view"
        self.render()
        if viewer.model is not None and not viewer.model.ready:
            self._poll = doc.add_periodic_callback(self._model_poll, 500)

    @property
    def store(self) -> WindowStore:
        return self.v.store(self.split)

    def _model_poll(self) -> None:
        if self.v.model.ready:
            self.doc.remove_periodic_callback(self._poll)
            if self.worst:
                self._apply_filters()  # rank by the model's errors now
            self.render()

    # --------------------------------------------------------------- selection
    def _apply_filters(self) -> None:
        st = self.store
        sel = st.select(lat=self.filters["lat"], lon=self.filters["lon"],
                        agent_type=self.filters["agent"])
        self.ranked = ""
        if self.worst:
            total = st.n if sel is None else len(sel)
            sample = view_data.sample_indices(sel, st.n, self.v.error_sample)
            errs, what = self.v.errors(self.split, sample)
            order = np.argsort(-np.nan_to_num(errs, nan=-1.0), kind="stable")
            sel = sample[order[:self.worst]]
            scope = (f"all {total:,} windows" if len(sample) == total else
                     f"a sample of {len(sample):,} of {total:,} windows, spread evenly")
            self.ranked = f"worst {len(sel)} by {what} ADE over {scope}"
        self.selection = sel

    def _position(self) -> int | None:
        if self.selection is None:
            return self.current
        hit = np.flatnonzero(self.selection == self.current)
        return int(hit[0]) if len(hit) else None

    def step(self, delta: int) -> None:
        n = len(self.store)
        if self.selection is None:
            self.current = int(np.clip(self.current + delta, 0, n - 1))
        elif len(self.selection):
            pos = self._position()
            if pos is None:  # off the selection: the nearest selected window that way
                pos = -1 if delta > 0 else len(self.selection)
                if not self.worst:
                    pos = int(np.searchsorted(self.selection, self.current)) - \
                        (1 if delta > 0 else 0)
            pos = int(np.clip(pos + delta, 0, len(self.selection) - 1))
            self.current = int(self.selection[pos])
        self.render()

    # --------------------------------------------------------------- callbacks
    def _on_id(self, _attr, _old, new) -> None:
        try:
            i = int(str(new).strip())
        except ValueError:
            self.layout.status.text = f"<b>window id {new!r} is not a number</b>"
            return
        if i == self.current:
            return
        if not 0 <= i < len(self.store):
            self.layout.status.text = (f"<b>window {i} is out of range: {self.split} has "
                                       f"{len(self.store):,} windows</b>")
            return
        self.current = i
        self.render()

    def _on_split(self, _attr, _old, new) -> None:
        self.split = new
        self.current = 0
        self._apply_filters()
        self._first_of_selection()

    def _on_filter(self, key: str, value: str) -> None:
        self.filters[key] = value
        self._apply_filters()
        self._first_of_selection()

    def _on_worst(self, value) -> None:
        self.worst = max(0, int(value or 0))
        self._apply_filters()
        self._first_of_selection()

    def _first_of_selection(self) -> None:
        if self.selection is not None and len(self.selection) and \
                (self.worst or self._position() is None):
            self.current = int(self.selection[0])
        self.render()

    # --------------------------------------------------------------- drawing
    def render(self) -> None:
        lay = self.layout
        try:
            payload = self.v.payload(self.split, self.current)
        except (ViewError, IndexError) as e:  # a mismatched record, an empty split
            lay.status.text = f"<b>{e}</b>"
            return
        lay.show(payload)
        if self.selection is None:
            where = f"{self.current + 1:,} of {len(self.store):,} windows"
        else:
            pos = self._position()
            at = "not in the selection" if pos is None else f"{pos + 1:,}"
            where = f"{at} of {len(self.selection):,} selected"
        active = [f"{k}={v}" for k, v in self.filters.items() if v != ANY]
        lay.status.text = (f'<span class="view-where"><b>{self.split} window '
                           f'{self.current}</b>: {where}'
                           + (f"; filter {', '.join(active)}" if active else "")
                           + (f"; {self.ranked}" if self.ranked else "")
                           + ("" if self.selection is None or len(self.selection)
                              else "; <b>no window matches</b>") + "</span>")
        q = {"split": self.split, "id": self.current,
             **{k: v for k, v in self.filters.items() if v != ANY}}
        if self.worst:
            q["worst"] = self.worst
        lay.link.text = "?" + urlencode(q)


def serve(viewer: Viewer, *, port: int = 5006, address: str = "127.0.0.1",
          show: bool = True) -> Server:
    """Start the Bokeh server (returns it started; call `server.io_loop.start()`)."""
    def app(doc):
        Session(viewer, doc, doc.session_context.request.arguments)

    hosts = [f"{h}:{port}" for h in ("localhost", "127.0.0.1", address)]
    server = Server({"/": app}, port=port, address=address,
                    allow_websocket_origin=sorted(set(hosts)))
    server.start()
    if show:
        server.io_loop.add_callback(server.show, "/")
    return server


# ------------------------------------------------------------------------- static
_STATIC_JS = """
const ids = store.data.id;
function show(k) {
  k = Math.max(0, Math.min(ids.length - 1, k));
  const p = JSON.parse(store.data.json[k]);
  for (const [name, src] of Object.entries(sources)) { src.data = p.sources[name]; }
  xr.start = p.range[0]; xr.end = p.range[1]; yr.start = p.range[2]; yr.end = p.range[3];
  info.text = p.info; text.text = p.text;
  status.text = `<b>${p.split} window ${p.id}</b>: ${k + 1} of ${ids.length} in this page`;
  if (idbox.value !== String(p.id)) { idbox.value = String(p.id); }
  window.history.replaceState(null, '', '#window=' + p.id);
}
function current() { return ids.indexOf(Number(idbox.value)); }
"""


def write_static(viewer: Viewer, split: str, ids: list[int], out: str | Path) -> Path:
    """One self-contained HTML page of windows `ids` (inline resources, works offline)."""
    if not ids:
        raise ViewError("no window to write: the filters match none")
    lay = Layout(splits=viewer.splits, split=split, static=True)
    payloads = [viewer.payload(split, i) for i in ids]
    store = ColumnDataSource(data={"id": [p["id"] for p in payloads],
                                   "json": [json.dumps(p) for p in payloads]})
    args = {"store": store, "sources": lay.sources, "xr": lay.x_range, "yr": lay.y_range,
            "info": lay.info, "text": lay.text, "status": lay.status,
            "idbox": lay.window_id}
    lay.prev.js_on_click(CustomJS(args=args, code=_STATIC_JS + "show(current() - 1);"))
    lay.next.js_on_click(CustomJS(args=args, code=_STATIC_JS + "show(current() + 1);"))
    lay.window_id.js_on_change("value", CustomJS(args=args, code=_STATIC_JS + """
const k = current();
if (k >= 0) { show(k); } else { status.text = `<b>window ${idbox.value} is not in this page
</b> (it holds ${ids.join(', ')})`; }"""))
    lay.show(payloads[0])
    lay.status.text = f"<b>{split} window {ids[0]}</b>: 1 of {len(ids)} in this page"
    doc = Document(title=f"cotdrive_jax view: {split} {ids[0]}..{ids[-1]}")
    doc.add_root(lay.root)
    doc.js_on_event(DocumentReady, CustomJS(args=args, code=_STATIC_JS + """
const m = window.location.hash.match(/window=(\\d+)/);
if (m && ids.indexOf(Number(m[1])) >= 0) { show(ids.indexOf(Number(m[1]))); }"""))
    html_text = file_html(doc, INLINE, title=doc.title)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(html_text, encoding="utf-8")
    tmp.replace(out)
    return out
