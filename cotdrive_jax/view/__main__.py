"""python -m cotdrive_jax.view: see cotdrive_jax/view/__init__.py."""

from __future__ import annotations

import argparse
import logging
import sys
import time

from cotdrive_jax import cli_logging
from cotdrive_jax.data.tasks import SPLITS
from cotdrive_jax.view import data as view_data
from cotdrive_jax.view.app import ERROR_SAMPLE, Viewer, serve, write_static
from cotdrive_jax.view.data import AGENT_TYPES, ANY, ViewError

log = logging.getLogger("cotdrive_jax.view")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m cotdrive_jax.view",
                                description="Browse prepared windows, a model's modes and "
                                            "the teacher's chain of thought in a web page.")
    p.add_argument("--windows", required=True, help="prepared windows folder")
    p.add_argument("--text", help="text dataset folder (teacher dialogue + annotation)")
    p.add_argument("--student", help="student annotation folder (lm.annotate) of the "
                                     "same windows")
    p.add_argument("--workdir", help="training workdir: draw its predicted modes")
    p.add_argument("--split", default="test", choices=SPLITS)
    p.add_argument("--window", type=int, default=None, help="first window shown")
    p.add_argument("--port", type=int, default=5006)
    p.add_argument("--address", default="127.0.0.1")
    p.add_argument("--no-browser", action="store_true", help="do not open a browser tab")
    p.add_argument("--error-sample", type=int, default=ERROR_SAMPLE,
                   help="'worst N' ranks at most this many windows, spread over the filter")
    p.add_argument("--out", help="write a static HTML page (inline resources, offline) "
                                 "instead of serving")
    p.add_argument("--count", type=int, default=20, help="windows in the --out page")
    p.add_argument("--lat", default=ANY, help="--out: lateral label filter")
    p.add_argument("--lon", default=ANY, help="--out: longitudinal label filter")
    p.add_argument("--agent", default=ANY, choices=(ANY, *AGENT_TYPES),
                   help="--out: target agent type filter")
    p.add_argument("--worst", type=int, default=0, help="--out: the N worst windows")
    return p


def static_ids(viewer: Viewer, args) -> list[int]:
    st = viewer.store(args.split)
    sel = st.select(lat=args.lat, lon=args.lon, agent_type=args.agent)
    if args.worst:
        if viewer.model is not None:
            viewer.model.wait()
        sample = view_data.sample_indices(sel, st.n, viewer.error_sample)
        errs, _ = viewer.errors(args.split, sample)
        order = (-errs).argsort(kind="stable")
        return [int(i) for i in sample[order[:args.worst]]][:args.count]
    ids = range(st.n) if sel is None else [int(i) for i in sel]
    start = 0
    if args.window is not None:
        start = next((k for k, i in enumerate(ids) if i >= args.window), len(ids))
    return list(ids[start:start + args.count])


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    cli_logging.setup()
    t0 = time.perf_counter()
    try:
        viewer = Viewer(args.windows, args.split, text=args.text, student=args.student,
                        workdir=args.workdir, error_sample=args.error_sample,
                        background=args.out is None)
        if args.out:
            if viewer.model is not None and viewer.model.error:
                raise ViewError(viewer.model.error)
            path = write_static(viewer, args.split, static_ids(viewer, args), args.out)
            print(f"{path}  ({time.perf_counter() - t0:.1f} s)")
            return
        query = "" if args.window is None else f"?split={args.split}&id={args.window}"
        server = serve(viewer, port=args.port, address=args.address,
                       show=not args.no_browser)
    except (ViewError, ValueError, IndexError) as e:
        print(f"view: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    except OSError as e:  # e.g. the port is taken
        print(f"view: error: {e.strerror or e} ({args.address}:{args.port})", file=sys.stderr)
        raise SystemExit(2) from None
    print(f"http://{args.address}:{args.port}/{query}  (store opened and server started in "
          f"{time.perf_counter() - t0:.1f} s; Ctrl-C stops)", flush=True)
    try:
        server.io_loop.start()
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
