"""The size limits of the package's layout (docs/architecture.md): modules and functions
small enough to read in one sitting."""

from __future__ import annotations

import ast
from pathlib import Path

import microdepth

ROOT = Path(microdepth.__file__).parent
#: The compiled kernel and its loop: one numba function, kept whole for speed.
EXEMPT_MODULES = {"physics/_kernels.py"}
EXEMPT_FUNCTIONS = {("physics/_kernels.py", "_pool_kernel")}
MAX_MODULE_LINES = 500
MAX_FUNCTION_CODE_LINES = 60


def _modules() -> list[Path]:
    return sorted(ROOT.rglob("*.py"))


def _code_lines(lines: list[str], node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """Lines of code of a function: not blank, not a comment, its docstring left out."""
    body = node.body
    first = body[0]
    has_doc = isinstance(first, ast.Expr) and isinstance(
        getattr(first, "value", None), ast.Constant
    )
    start = (first.end_lineno or first.lineno) + 1 if has_doc else first.lineno
    text = lines[start - 1 : node.end_lineno]
    return sum(1 for line in text if line.strip() and not line.strip().startswith("#"))


def test_no_module_is_over_500_lines():
    long = {}
    for path in _modules():
        name = path.relative_to(ROOT).as_posix()
        n = len(path.read_text().splitlines())
        if n > MAX_MODULE_LINES and name not in EXEMPT_MODULES:
            long[name] = n
    assert long == {}


def test_no_function_is_over_60_lines_of_code():
    long = {}
    for path in _modules():
        name = path.relative_to(ROOT).as_posix()
        lines = path.read_text().splitlines()
        for node in ast.walk(ast.parse("\n".join(lines))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = _code_lines(lines, node)
                if n > MAX_FUNCTION_CODE_LINES and (name, node.name) not in EXEMPT_FUNCTIONS:
                    long[f"{name}:{node.name}"] = n
    assert long == {}


def test_the_counter_counts_code_only():
    source = 'def f():\n    """Doc.\n\n    More."""\n    # a comment\n\n    x = 1\n    return x\n'
    node = ast.parse(source).body[0]
    assert isinstance(node, ast.FunctionDef)
    assert _code_lines(source.splitlines(), node) == 2
