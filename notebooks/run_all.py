"""Execute the notebooks of this folder, keep their outputs, time them.

    python notebooks/run_all.py                      # all six, in place (outputs + run_times.json)
    python notebooks/run_all.py chain_of_thought     # some of them, in place
    python notebooks/run_all.py --check              # CI: execute copies in a temporary
                                                     # folder; the repository is untouched
    python notebooks/run_all.py --verify             # no execution: the committed notebooks
                                                     # have outputs, no absolute paths

Each notebook runs in a fresh kernel with notebooks/ as its working directory (as in
Jupyter) and HF_HUB_OFFLINE=1; the files a notebook makes (SUMO scenes, windows, runs) go
to a temporary folder (TMPDIR points into one that this script removes afterwards).
A failing cell fails the run (exit 1, after the other notebooks). Outputs are cleaned
before they are kept: progress-bar redraws collapse to their last state, and the
temporary folder, the repository, the home folder and the Python installation are
written as <tmp>, <repo>, ~ and <python>; then no output may still hold an absolute path
of this machine ('/tmp/', '/work/', '/home/', '/root/', ...) or the value of a secret-like
environment variable (`*KEY*`, `*TOKEN*`, `*SECRET*`, `*PASSWORD*`), or the run fails.
Wall times are printed and, in place, written to notebooks/run_times.json.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import re
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
# In reading order: data, text, forecaster, uncertainty, deployment, the student.
NOTEBOOKS = ("explore_windows", "chain_of_thought", "train_and_forecast",
             "ensembles_and_uncertainty", "export_and_speed", "distillation")
TIMES = HERE / "run_times.json"
CELL_TIMEOUT_S = 1200  # generous: a shared, loaded machine stretches the sweep cell to minutes
# Run in each kernel before the first cell: tqdm.auto (bert-score imports it) warns on
# every import that ipywidgets is absent; the notebooks show no bars anyway.
KERNEL_SETUP = ("import warnings; warnings.filterwarnings('ignore', "
                "message='IProgress not found')")
# Absolute paths of a machine that must not reach a committed output.
FORBIDDEN = ("/tmp/", "/work/", "/home/", "/root/", "/Users/", "/private/var/", "/var/folders/")
SECRET_NAME = re.compile(r"KEY|TOKEN|SECRET|PASSWORD|PASSWD|CREDENTIAL", re.I)
TEXT_MIMES = ("text/plain", "text/html", "text/markdown", "text/latex", "application/json")


def notebook_path(name: str) -> Path:
    return HERE / f"{name}.ipynb"


# ---------------------------------------------------------------------------- cleaning
def _replacements(scratch: Path | None) -> list[tuple[str, str]]:
    """(absolute prefix, placeholder), longest first, so that nested paths map once."""
    pairs = []
    for path, name in ((scratch, "<tmp>"), (REPO, "<repo>"), (Path.home(), "~"),
                       (Path(sys.prefix), "<python>"), (Path(sys.base_prefix), "<python>"),
                       (Path(tempfile.gettempdir()), "<tmp>")):
        if path is None:
            continue
        for variant in {str(path), str(Path(path).resolve())}:
            if len(variant) > 1:
                pairs.append((variant, name))
    return sorted(set(pairs), key=lambda p: -len(p[0]))


def _collapse_redraws(text: str) -> str:
    """What a terminal shows: each line's text after its last carriage return."""
    return "\n".join(line.rsplit("\r", 1)[-1] if "\r" in line.rstrip("\r") else
                     line.rstrip("\r") for line in text.split("\n"))


def _scrub(text: str, pairs: list[tuple[str, str]]) -> str:
    for prefix, name in pairs:
        text = text.replace(prefix, name)
    return text


def clean(nb, scratch: Path | None) -> None:
    """Collapse progress redraws, write machine paths as placeholders, drop timings."""
    pairs = _replacements(scratch)
    for cell in nb.cells:
        cell.get("metadata", {}).pop("execution", None)
        for out in cell.get("outputs", []):
            if out.get("output_type") == "stream":
                out["text"] = _scrub(_collapse_redraws(out["text"]), pairs)
            elif out.get("output_type") == "error":
                out["traceback"] = [_scrub(t, pairs) for t in out.get("traceback", [])]
                out["evalue"] = _scrub(out.get("evalue", ""), pairs)
            for mime in TEXT_MIMES:
                data = out.get("data", {})
                if mime in data and isinstance(data[mime], str):
                    data[mime] = _scrub(data[mime], pairs)


def _secrets() -> list[str]:
    return [v for k, v in os.environ.items() if SECRET_NAME.search(k) and len(v) >= 8]


def _texts(nb):
    """(cell number, text) of every source and every text output (images skipped)."""
    for i, cell in enumerate(nb.cells):
        yield i, cell.get("source", "")
        for out in cell.get("outputs", []):
            if out.get("output_type") == "stream":
                yield i, out.get("text", "")
            elif out.get("output_type") == "error":
                yield i, "\n".join(out.get("traceback", []))
            for mime in TEXT_MIMES:
                value = out.get("data", {}).get(mime)
                if value is not None:
                    yield i, value if isinstance(value, str) else json.dumps(value)


def leaks(nb) -> list[str]:
    """Absolute machine paths or secret values left in a notebook, one line each."""
    found = []
    secrets = _secrets()
    for i, text in _texts(nb):
        for bad in FORBIDDEN:
            at = text.find(bad)
            if at >= 0:
                found.append(f"cell {i}: {text[max(0, at - 30):at + 50]!r}")
        found += [f"cell {i}: the value of a secret-like environment variable"
                  for s in secrets if s in text]
    return found


def problems(nb, name: str) -> list[str]:
    """What a committed, executed notebook must not lack or hold (run_all --verify)."""
    out = []
    cells = nb.cells
    if not cells or cells[0].cell_type != "markdown":
        out.append("the first cell is not a markdown cell (the question it answers)")
    elif len(cells) > 1 and cells[1].cell_type == "markdown":
        out.append("more than one markdown cell at the start")
    code = [c for c in cells if c.cell_type == "code"]
    if not code:
        out.append("no code cell")
    for i, c in enumerate(cells):
        if c.cell_type != "code":
            continue
        if c.get("execution_count") is None:
            out.append(f"cell {i} was not executed")
        if any(o.get("output_type") == "error" for o in c.get("outputs", [])):
            out.append(f"cell {i} has an error output")
    if not any("image/png" in o.get("data", {}) for c in code for o in c.get("outputs", [])):
        out.append("no embedded PNG (plots are kept as image/png outputs)")
    out += leaks(nb)
    return [f"{name}: {p}" for p in out]


# --------------------------------------------------------------------------- executing
def _kernel_env(scratch: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.update({
        "HF_HUB_OFFLINE": "1",  # shipped weights only; never a hub
        "TQDM_DISABLE": "1",  # no progress bars in the kept outputs
        "JAX_PLATFORMS": env.get("JAX_PLATFORMS", "cpu"),
        "TMPDIR": str(scratch),  # the notebooks' scratch folders, removed afterwards
        "PYDEVD_DISABLE_FILE_VALIDATION": "1",
        # This checkout's package, whatever an editable install elsewhere points at.
        "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")])),
    })
    return env


def _children_cpu_s() -> float:
    """CPU seconds of this process's finished children (the kernel, and what it ran)."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def execute(name: str, scratch: Path):
    """Run notebook `name` in a fresh kernel; (notebook with outputs, wall seconds, CPU
    seconds of the kernel and its subprocesses, error)."""
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError

    nb = nbformat.read(notebook_path(name), as_version=4)
    work = scratch / name
    work.mkdir(parents=True, exist_ok=True)
    saved = dict(os.environ)
    os.environ.clear()
    os.environ.update(_kernel_env(work))  # the kernel inherits this process's environment
    client = NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                            resources={"metadata": {"path": str(HERE)}}, record_timing=False,
                            extra_arguments=[f"--IPKernelApp.exec_lines={KERNEL_SETUP}"])
    t0, cpu0 = time.perf_counter(), _children_cpu_s()
    error = None
    try:
        client.execute()
    except CellExecutionError as e:
        error = str(e)
    finally:
        os.environ.clear()
        os.environ.update(saved)
    seconds = time.perf_counter() - t0
    cpu = _children_cpu_s() - cpu0  # the kernel is reaped at the end of execute()
    clean(nb, work)
    if error is not None:
        error = _scrub(error, _replacements(work))
    return nb, seconds, cpu, error


def write_times(times: dict[str, float], cpu: dict[str, float]) -> None:
    """Wall seconds per notebook, and the CPU seconds of its kernel and subprocesses
    (on a machine shared with other jobs the wall time stretches, the CPU time far less)."""
    old = json.loads(TIMES.read_text()) if TIMES.exists() else {}
    seconds = {**old.get("seconds", {}), **{k: round(v, 1) for k, v in times.items()}}
    seconds = {k: seconds[k] for k in NOTEBOOKS if k in seconds}
    cpu_s = {**old.get("cpu_seconds", {}), **{k: round(v, 1) for k, v in cpu.items()}}
    cpu_s = {k: cpu_s[k] for k in NOTEBOOKS if k in cpu_s}
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    TIMES.write_text(json.dumps({
        "seconds": seconds, "total_s": round(sum(seconds.values()), 1),
        "cpu_seconds": cpu_s, "load_average_at_end": load,
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "python": platform.python_version()},
        "command": "python notebooks/run_all.py",
    }, indent=1) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("names", nargs="*", help=f"notebooks to run (default all: "
                                            f"{', '.join(NOTEBOOKS)})")
    p.add_argument("--check", action="store_true",
                   help="execute copies in a temporary folder; write nothing here")
    p.add_argument("--verify", action="store_true",
                   help="execute nothing: check the committed notebooks")
    args = p.parse_args(argv)
    names = args.names or list(NOTEBOOKS)
    unknown = [n for n in names if n not in NOTEBOOKS]
    if unknown:
        p.error(f"unknown notebook(s) {unknown}; choose from {', '.join(NOTEBOOKS)}")
    if args.verify:
        import nbformat

        bad = [x for n in names
               for x in problems(nbformat.read(notebook_path(n), as_version=4), n)]
        print("\n".join(bad) or f"{len(names)} notebooks: executed, no absolute paths")
        return 1 if bad else 0

    import nbformat

    scratch = Path(tempfile.mkdtemp(prefix="cotdrive-notebooks-"))
    times, cpu, failed = {}, {}, []
    try:
        for name in names:
            print(f"{name}: running ...", flush=True)
            nb, seconds, cpu[name], error = execute(name, scratch)
            times[name] = seconds
            bad = problems(nb, name) if error is None else [f"{name}: {error}"]
            if bad:
                failed.append(name)
                print("\n".join(bad), file=sys.stderr, flush=True)
            elif not args.check:
                nbformat.write(nb, notebook_path(name))
            print(f"{name}: {'FAILED' if name in failed else 'ok'} in {seconds:.0f} s "
                  f"({cpu[name]:.0f} CPU s)", flush=True)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    width = max(len(n) for n in times)
    print("\n".join(f"  {n:<{width}}  {s:6.1f} s  {cpu[n]:6.1f} CPU s"
                    for n, s in times.items()))
    print(f"  {'total':<{width}}  {sum(times.values()):6.1f} s  {sum(cpu.values()):6.1f} CPU s")
    if not args.check and times:
        write_times({n: s for n, s in times.items() if n not in failed},
                    {n: s for n, s in cpu.items() if n not in failed})
        print(f"-> {TIMES.relative_to(REPO)}")
    print(f"{len(times) - len(failed)} passed, {len(failed)} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
