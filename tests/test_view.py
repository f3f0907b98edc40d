"""The scene viewer (cotdrive_jax.view): lazy reads, folder errors, a real browser.

The browser test starts `python -m cotdrive_jax.view` on small generated windows, a text
dataset of the analytic teacher, a fake student's annotations and a tiny trained workdir,
then drives headless Chromium (Debian's `chromium`, handed to Playwright as its
executable: nothing is downloaded). It skips, saying why, where either is missing.
VIEW_SCREENSHOT=PATH also saves its screenshot there (docs/images/viewer.png).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cotdrive_jax.data import store
from cotdrive_jax.metrics import default_horizons
from cotdrive_jax.text import build_dataset as bd
from cotdrive_jax.text.jsonl import read_jsonl, write_jsonl
from cotdrive_jax.view import __main__ as view_main
from cotdrive_jax.view import data as view_data
from cotdrive_jax.view.app import Viewer, write_static
from tests.fixtures import stop_process
from tests.window_fixtures import lane_markings_for, small_task, write_prepared

REPO = Path(__file__).resolve().parents[1]
COUNTS = {"train": 16, "val": 8, "test": 12}
TEXT_DIM = 8


def make_view_data(root: Path, *, run: bool = True) -> Path:
    """root/windows, root/text (analytic teacher + random features), root/student (the
    teacher's records with another annotation, as lm.annotate writes them) and, with
    `run`, root/run: a workdir of the tiny config (`tiny_workdir`)."""
    task = small_task("highway", hist_steps=6, fut_steps=10)
    write_prepared(root / "windows", task, COUNTS, seed=0, lane_markings=lane_markings_for(1))
    bd.build_text_dataset(windows=root / "windows", out=root / "text", progress=False)
    feats = root / "text" / "features" / "fake-encoder-max"
    feats.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for split, n in COUNTS.items():
        np.save(feats / f"{split}.npy", rng.normal(size=(n, TEXT_DIM)).astype(np.float32))
    (root / "student").mkdir()
    shutil.copy(root / "text" / "meta.json", root / "student" / "meta.json")
    recs = read_jsonl(root / "text" / "test.jsonl")
    for r in recs:
        r.update(steps={}, cot=False, teacher="student:fake", parsed=True,
                 annotation=r["annotation"].replace("Future: 1s (", "Future: 1s (1.0"))
    write_jsonl(root / "student" / "test.jsonl", recs)
    if run:
        tiny_workdir(root, root / "run")
    return root


def tiny_workdir(root: Path, workdir: Path) -> Path:
    """A workdir of the tiny config on root's data. VIEW_TEST_TRAIN=1 trains it for one
    step (train_and_evaluate: ~80 s of compiling on 2 busy cores); by default its
    initial parameters are saved as train.py saves its best checkpoint (config.json +
    best/), which restores the same way and keeps this test under a minute."""
    from cotdrive_jax import train
    from cotdrive_jax.data import forecast_inputs
    from cotdrive_jax.training.checkpoints import RunCheckpoints

    c = train.load_config(f"{REPO / 'configs' / 'sumo_highway.py'}:tiny")
    c.data.windows, c.data.text = str(root / "windows"), str(root / "text")
    c.train.epochs, c.train.steps_per_epoch, c.eval.val_every = 1, 1, 0
    if os.environ.get("VIEW_TEST_TRAIN"):
        train.train_and_evaluate(c, workdir)
        return workdir
    c = train.resolve_config(c, forecast_inputs.task_of(c.data.windows), TEXT_DIM)
    workdir.mkdir(parents=True)
    train.save_config(c, workdir)
    _, params, rest = train.split_model(train.build_model(c.model, c.seed))
    ckpts = RunCheckpoints(workdir)
    ckpts.save_best(0, {"params": params, "rest": rest}, {"val": None})
    ckpts.close()
    return workdir


@pytest.fixture(scope="module")
def untrained(tmp_path_factory):
    return make_view_data(tmp_path_factory.mktemp("view"), run=False)


def run_cli(args: list[str], capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as e:
        view_main.main(args)
    return e.value.code, capsys.readouterr().err


# ------------------------------------------------------------------------ lazy reads
def test_store_stays_memory_mapped_and_filters_read_label_columns(untrained):
    st = view_data.WindowStore(untrained / "windows", "test")
    assert all(isinstance(v, np.memmap) for v in st.arrays.values())
    assert len(st) == COUNTS["test"] and st.horizons == default_horizons(
        rate_hz=st.task.rate_hz, fut_steps=st.task.fut_steps)
    arrays = store.load_split(untrained / "windows", "test", mmap=False)
    sel = st.select(lat="left", agent_type="truck")
    want = np.flatnonzero((arrays["lat"] == 1) & (arrays["agent_type"][:, 0] == 2))
    np.testing.assert_array_equal(sel, want)
    assert st.select() is None
    with pytest.raises(ValueError, match="lat filter 'sideways'"):
        st.select(lat="sideways")
    assert view_data.windows_fingerprint(st.root) == bd.windows_fingerprint(st.root)
    assert view_data.window_id(st.arrays, 3) == bd.window_id(st.arrays, 3)
    np.testing.assert_array_equal(view_data.sample_indices(None, 10, 4), [0, 3, 6, 9])
    np.testing.assert_array_equal(view_data.sample_indices(np.array([2, 5]), 10, 4), [2, 5])


def test_text_index_finds_records_by_bisection(untrained, tmp_path):
    st = view_data.WindowStore(untrained / "windows", "test")
    ti = view_data.TextIndex(untrained / "text", "test", st)
    for r in read_jsonl(untrained / "text" / "test.jsonl"):
        assert ti.get(r["index"]) == r
    # A big file with gaps (a --limit build): every present index found, absent ones None.
    folder = tmp_path / "big"
    folder.mkdir()
    shutil.copy(untrained / "text" / "meta.json", folder / "meta.json")
    present = list(range(0, 30_000, 3))
    write_jsonl(folder / "test.jsonl", ({"id": None, "index": i, "pad": "x" * (i % 700)}
                                        for i in present))
    big = view_data.TextIndex(folder, "test", st)
    for i in (0, 3, 2997, 15_000, 29_997):
        assert big.get(i)["index"] == i
    for i in (1, 2998, 29_998, 40_000):
        assert big.get(i) is None


def test_static_page_is_self_contained(untrained, tmp_path):
    viewer = Viewer(untrained / "windows", "test", text=untrained / "text",
                    student=untrained / "student")
    out = write_static(viewer, "test", [0, 1, 2], tmp_path / "page.html")
    page = out.read_text()
    assert "<script src=" not in page and "cdn.bokeh.org" not in page  # inline resources
    assert "turn 1: background" in page and "Final annotation" in page
    assert "student:fake" in page


def test_session_browses_filters_and_names_the_view_in_the_url(untrained):
    from bokeh.document import Document

    from cotdrive_jax.view.app import Session

    viewer = Viewer(untrained / "windows", "test", text=untrained / "text")
    lat = store.load_split(untrained / "windows", "test", mmap=False)["lat"]
    s = Session(viewer, Document(), {"split": [b"test"], "id": [b"4"]})
    assert s.current == 4 and s.layout.link.text == "?split=test&id=4"
    s.step(+1)
    s.step(-1)
    s.step(-1)
    assert s.current == 3 and s.layout.window_id.value == "3"
    s._on_id("value", "3", "9")
    assert s.current == 9 and "id=9" in s.layout.link.text
    s._on_id("value", "9", "999")  # out of range: stays, says so
    assert s.current == 9 and "out of range" in s.layout.status.text
    s._on_filter("lat", "left")
    left = list(np.flatnonzero(lat == 1))
    assert len(left) >= 2, "the fixture needs two left windows"
    here = 9 if 9 in left else left[0]  # stays where it matches, else the first match
    assert s.current == here and "lat=left" in s.layout.link.text
    s.step(+1)
    assert s.current == left[min(left.index(here) + 1, len(left) - 1)]
    s._on_filter("lat", "any")
    s._on_worst(3)
    cv = view_data.cv_errors(viewer.store("test"), np.arange(COUNTS["test"]))
    worst = np.argsort(-cv, kind="stable")[:3]
    assert s.current == worst[0] and "worst=3" in s.layout.link.text
    s.step(+1)
    assert s.current == worst[1]
    assert "worst 3 by constant velocity ADE over all 12 windows" in s.layout.status.text
    # The URL's query restores the same view in a new session.
    q = {k: [v.encode()] for k, v in (kv.split("=") for kv in
                                      s.layout.link.text[1:].split("&"))}
    again = Session(viewer, Document(), q)
    assert again.current == s.current and again.layout.status.text == s.layout.status.text


# ---------------------------------------------------------------------------- errors
def test_folder_errors_are_one_line(untrained, tmp_path, capsys):
    w, t = str(untrained / "windows"), str(untrained / "text")
    code, err = run_cli(["--windows", str(tmp_path / "nope"), "--out", "x.html"], capsys)
    assert code == 2 and err.count("\n") == 1 and "--windows" in err and "no such" in err
    # Text of another windows folder.
    other = write_prepared(tmp_path / "other", small_task("highway", hist_steps=6,
                                                          fut_steps=10), COUNTS, seed=9)
    code, err = run_cli(["--windows", str(other), "--text", t, "--out", "x.html"], capsys)
    assert code == 2 and err.count("\n") == 1
    assert f"--text {t}: annotates another windows folder" in err
    # A workdir trained on another task.
    run = tmp_path / "run"
    (run / "checkpoints" / "1").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"task": "urban", "model": {
        "hist_steps": 16, "fut_steps": 25, "num_agents": 9}}))
    code, err = run_cli(["--windows", w, "--workdir", str(run), "--out", "x.html"], capsys)
    assert code == 2 and err.count("\n") == 1
    assert f"--workdir {run}: trained on another task" in err
    code, err = run_cli(["--windows", w, "--workdir", str(tmp_path), "--out", "x.html"],
                        capsys)
    assert code == 2 and "no config.json" in err
    code, err = run_cli(["--windows", w, "--split", "val", "--student", str(tmp_path),
                         "--out", "x.html"], capsys)
    assert code == 2 and "--student" in err and "no meta.json" in err
    assert "Traceback" not in err


# --------------------------------------------------------------------------- browser
def _chromium() -> str | None:
    return os.environ.get("CHROMIUM") or shutil.which("chromium") or \
        shutil.which("chromium-browser")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_browser_shows_scene_modes_and_text(tmp_path):
    sync_api = pytest.importorskip(
        "playwright.sync_api", reason="playwright is not installed (pip install playwright, "
                                      "the dev extra)")
    exe = _chromium()
    if exe is None:
        pytest.skip("no Chromium executable (apt-get install chromium, or set CHROMIUM)")
    root = make_view_data(tmp_path)
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "cotdrive_jax.view", "--windows", str(root / "windows"),
           "--text", str(root / "text"), "--student", str(root / "student"),
           "--workdir", str(root / "run"), "--port", str(port), "--no-browser"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        line, deadline = "", time.time() + 60
        while "http://" not in line and time.time() < deadline and proc.poll() is None:
            line = proc.stdout.readline()
        assert "http://" in line, f"the viewer did not start: {line}"
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=exe, headless=True,
                                         args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1500, "height": 1100})
            page.goto(f"http://127.0.0.1:{port}/?split=test&id=2", timeout=30_000)
            page.wait_for_selector("canvas", timeout=30_000)

            def rows_of(name: str) -> int:
                return page.evaluate(
                    f"Bokeh.documents[0].get_model_by_name('src_{name}').data"
                    f"[Object.keys(Bokeh.documents[0].get_model_by_name('src_{name}')"
                    f".data)[0]].length")

            # The scene (boxes, histories), then the modes once the model has loaded.
            page.wait_for_function(
                "() => Bokeh.documents.length && Bokeh.documents[0]"
                ".get_model_by_name('src_boxes').data.xs.length > 0", timeout=30_000)
            assert rows_of("hist") > 0 and rows_of("lanes") > 0
            page.wait_for_function(
                "() => Bokeh.documents[0].get_model_by_name('src_modes').data.xs.length > 0",
                timeout=60_000)
            assert rows_of("best") == 1 and rows_of("cv") == 1 and rows_of("teacher_pts") > 0
            text = page.locator(".view-teacher").inner_text()
            assert "turn 1: background" in text and "turn 4: prediction" in text
            assert "Final annotation" in text and "Future:" in text
            assert "Student (student:fake)" in page.locator(".view-student").inner_text()
            assert "test 2 of 12" in page.locator(".view-ids").inner_text()
            assert page.locator(".view-errors").count() == 1
            # Next: window 3, and the URL names it.
            page.locator(".view-next button").click()
            page.wait_for_function("() => window.location.search.includes('id=3')",
                                   timeout=15_000)
            assert "test window 3" in page.locator(".view-where").inner_text()
            # A label filter: the view moves to a window with that label.
            page.locator(".view-lat select").select_option("left")
            page.wait_for_function("() => window.location.search.includes('lat=left')",
                                   timeout=15_000)
            page.wait_for_timeout(500)
            assert page.locator(".view-lateral").inner_text().strip() == "left"
            assert "filter lat=left" in page.locator(".view-where").inner_text()
            shot = tmp_path / "viewer.png"
            page.screenshot(path=str(shot), full_page=True)
            assert shot.stat().st_size > 10_000
            if os.environ.get("VIEW_SCREENSHOT"):
                shutil.copy(shot, os.environ["VIEW_SCREENSHOT"])
            # The link reopens the same view in a new tab.
            url = page.url
            assert re.search(r"id=\d+", url)
            other = browser.new_page()
            other.goto(url)
            other.wait_for_function("() => Bokeh.documents.length > 0", timeout=30_000)
            other.wait_for_timeout(500)
            assert other.locator(".view-where").inner_text() == \
                page.locator(".view-where").inner_text()
            # The static page browses in JavaScript alone.
            static = write_static(Viewer(root / "windows", "test", text=root / "text"),
                                  "test", [4, 5, 6], tmp_path / "page.html")
            other.goto(static.as_uri() + "#window=5")
            other.wait_for_function("() => Bokeh.documents.length > 0", timeout=30_000)
            other.wait_for_timeout(300)
            assert "test 5 of 12" in other.locator(".view-ids").inner_text()
            other.locator(".view-next button").click()
            other.wait_for_function("() => window.location.hash === '#window=6'",
                                    timeout=10_000)
            assert "test 6 of 12" in other.locator(".view-ids").inner_text()
            assert "turn 1: background" in other.locator(".view-teacher").inner_text()
            browser.close()
    finally:
        stop_process(proc)
