"""The package's house rules, checked on its source (docs/architecture.md): modules with one
job stay under 500 lines, project modules are imported at module top (the import graph is
what import-linter's contracts check, and a function-level import hides a cycle), and a
function-level import of a third-party package says on its line, or the line above, why it
is deferred (an optional dependency, or a heavy one that a CLI's --help must not load)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "cotdrive_jax"
MAX_LINES = 500
MODULES = sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def _rel(path: Path) -> str:
    return str(path.relative_to(PACKAGE.parent))


def _function_imports(tree: ast.AST):
    """(node, module name) for every import inside a function body."""
    for fn in ast.walk(tree):
        if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        for node in ast.walk(fn):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    yield node, alias.name
            elif isinstance(node, ast.ImportFrom):
                yield node, ("." * node.level) + (node.module or "")


def test_modules_under_500_lines():
    long = {_rel(p): n for p in MODULES if (n := len(p.read_text().splitlines())) >= MAX_LINES}
    assert not long, f"modules of {MAX_LINES}+ lines (split them by job): {long}"


def test_project_imports_at_module_top():
    inside = []
    for path in MODULES:
        for node, name in _function_imports(ast.parse(path.read_text())):
            if name.startswith((".", "cotdrive_jax")):
                inside.append(f"{_rel(path)}:{node.lineno} imports {name} inside a function")
    assert not inside, "\n".join(inside)


def test_deferred_imports_say_why():
    silent = []
    for path in MODULES:
        lines = path.read_text().splitlines()
        for node, name in _function_imports(ast.parse("\n".join(lines))):
            # The reason sits on the import's line or above its block of imports.
            first = node.lineno - 1
            while first > 0 and lines[first - 1].strip().startswith(("import ", "from ")):
                first -= 1
            if "#" not in lines[node.lineno - 1] and not lines[first - 1].strip().startswith("#"):
                silent.append(f"{_rel(path)}:{node.lineno} defers `{name}` without a reason")
    assert not silent, "\n".join(silent)

