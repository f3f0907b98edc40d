"""Time to first view: start the viewer, open it in headless Chromium, wait for the scene.

    python -m cotdrive_jax.view.first_view --windows W [--text T] [--workdir RUN] \
        [--split test] [--query "lat=left&worst=50"] [--chromium /usr/bin/chromium]

Prints one JSON line: seconds from starting `python -m cotdrive_jax.view` to its
"ready" line (`serve_s`), to the browser showing the window's boxes (`first_view_s`),
to the modes drawn where a workdir is given (`modes_s`), and `query_s`, the time the
`--query` view (a filter, worst N) took after the first one. Needs playwright and a
Chromium executable (Debian's chromium package).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import time

from playwright.sync_api import sync_playwright

BOXES = ("() => window.Bokeh && Bokeh.documents.length && Bokeh.documents[0]"
         ".get_model_by_name('src_boxes').data.xs.length > 0")
MODES = "() => Bokeh.documents[0].get_model_by_name('src_modes').data.xs.length > 0"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--windows", required=True)
    p.add_argument("--text")
    p.add_argument("--workdir")
    p.add_argument("--split", default="test")
    p.add_argument("--query", default="", help="a second view to time, e.g. lat=left")
    p.add_argument("--chromium", default=os.environ.get("CHROMIUM") or
                   shutil.which("chromium") or "chromium")
    args = p.parse_args(argv)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "cotdrive_jax.view", "--windows", args.windows,
           "--split", args.split, "--port", str(port), "--no-browser"]
    for flag in ("text", "workdir"):
        if getattr(args, flag):
            cmd += [f"--{flag}", getattr(args, flag)]
    out: dict = {"windows": args.windows, "split": args.split}
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=args.chromium, headless=True,
                                     args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1500, "height": 1100})
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)
        try:
            line = ""
            while "http://" not in line:
                line = proc.stdout.readline()
                if not line and proc.poll() is not None:
                    raise SystemExit(f"the viewer exited ({proc.returncode})")
            out["serve_s"] = round(time.perf_counter() - t0, 2)
            page.goto(f"http://127.0.0.1:{port}/?split={args.split}")
            page.wait_for_function(BOXES, timeout=120_000)
            out["first_view_s"] = round(time.perf_counter() - t0, 2)
            if args.workdir:
                page.wait_for_function(MODES, timeout=300_000)
                out["modes_s"] = round(time.perf_counter() - t0, 2)
            if args.query:
                t1 = time.perf_counter()
                page.goto(f"http://127.0.0.1:{port}/?split={args.split}&{args.query}")
                page.wait_for_function(BOXES, timeout=300_000)
                out["query"] = args.query
                out["query_s"] = round(time.perf_counter() - t1, 2)
                out["status"] = page.locator(".view-where").inner_text()
        finally:
            proc.terminate()
            proc.wait(10)
            browser.close()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
