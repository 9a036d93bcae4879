"""The size rules of the project style (docs/architecture.md, "one job per file"): no function of
``ssavlad_torch/`` over 80 lines, no file over 500 lines. A function is counted from its ``def``
line to its last line, docstring and comments included (decorators not): what a reader scrolls
through. Nested functions and methods count on their own too. The failure lists every culprit."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "ssavlad_torch"
MAX_FUNCTION_LINES = 80
MAX_FILE_LINES = 500


def long_functions(source: str, max_lines: int = MAX_FUNCTION_LINES) -> list[tuple[str, int, int]]:
    """(qualified name, ``def`` line, length) of every function of ``source`` longer than ``max_lines``."""
    found = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            name = prefix
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = f"{prefix}{child.name}."
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = child.end_lineno - child.lineno + 1
                if n > max_lines:
                    found.append((name[:-1], child.lineno, n))
            visit(child, name)

    visit(ast.parse(source), "")
    return found


def _package_files() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def _function(name: str, body_lines: int, indent: str = "") -> str:
    """Source of a function: its def line, a two-line docstring, ``body_lines`` statements."""
    body = "".join(f"{indent}    x{i} = {i}\n" for i in range(body_lines))
    return f'{indent}def {name}():\n{indent}    """Doc\n{indent}    string."""\n{body}'


def test_the_checker_counts_the_docstring_and_names_methods() -> None:
    assert long_functions(_function("f", 77)) == []  # 1 + 2 + 77 = 80 lines: allowed
    assert long_functions(_function("f", 78)) == [("f", 1, 81)]  # the docstring tips it over
    src = "import os\n\n\nclass C:\n" + _function("short", 3, "    ") + _function("g", 78, "    ")
    assert long_functions(src) == [("C.g", 11, 81)]  # line 11: after the class line and short()


def test_no_function_over_80_lines() -> None:
    culprits = [f"{p.relative_to(REPO)}:{line} {name} ({n} lines)"
                for p in _package_files()
                for name, line, n in long_functions(p.read_text(encoding="utf-8"))]
    assert not culprits, f"functions over {MAX_FUNCTION_LINES} lines (split them):\n" + "\n".join(culprits)


def test_no_file_over_500_lines() -> None:
    culprits = [f"{p.relative_to(REPO)} ({n} lines)" for p in _package_files()
                if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_FILE_LINES]
    assert not culprits, f"files over {MAX_FILE_LINES} lines (one job per file):\n" + "\n".join(culprits)
