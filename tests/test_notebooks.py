"""The committed notebooks: executed, one markdown cell first, plots embedded, no machine
paths. Nothing is executed here (CI runs `python notebooks/run_all.py --check`)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.fixtures import load_script

REPO = Path(__file__).resolve().parents[1]
nbformat = pytest.importorskip("nbformat")


run_all = load_script(REPO / "notebooks" / "run_all.py", "notebooks_run_all")


@pytest.mark.parametrize("name", run_all.NOTEBOOKS)
def test_committed_notebook_is_executed_and_clean(name):
    nb = nbformat.read(run_all.notebook_path(name), as_version=4)
    assert run_all.problems(nb, name) == []
    assert nb.cells[0].source.lstrip().startswith("# "), "the question cell starts with a title"


def test_every_notebook_is_timed():
    times = json.loads(run_all.TIMES.read_text())
    assert set(times["seconds"]) == set(run_all.NOTEBOOKS)
    assert all(0 < s < 600 for s in times["seconds"].values())


def test_the_check_finds_paths_and_secrets(monkeypatch):
    from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook, new_output

    monkeypatch.setenv("SOME_API_KEY", "sk-not-a-real-key-123")
    cell = new_code_cell("print(1)", execution_count=1, outputs=[
        new_output("stream", name="stdout", text="wrote /tmp/x/windows\n"),
        new_output("execute_result", data={"text/plain": "'sk-not-a-real-key-123'"},
                   execution_count=1)])
    nb = new_notebook(cells=[new_markdown_cell("# Q"), cell])
    found = run_all.leaks(nb)
    assert any("/tmp/" in f for f in found) and any("secret" in f for f in found)
    assert any("no embedded PNG" in p for p in run_all.problems(nb, "x"))
    # Cleaning keeps a progress bar's last state and writes the repository as <repo>.
    cell.outputs[0]["text"] = f"read {REPO}/bench\n 50%\r100%\n"
    run_all.clean(nb, None)
    assert cell.outputs[0]["text"] == "read <repo>/bench\n100%\n"
