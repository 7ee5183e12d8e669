"""House rules that keep robustseg/ readable, checked on every run."""

from __future__ import annotations

import ast
from pathlib import Path

import robustseg

PACKAGE = Path(robustseg.__file__).resolve().parent
MAX_FUNCTION_LINES = 60
#: The synthetic-scene renderer builds whole scenes in a few long, linear functions.
EXEMPT = ("datasets/synthetic/",)


def _long_functions() -> list[str]:
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        relative = path.relative_to(PACKAGE).as_posix()
        if relative.startswith(EXEMPT):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = (node.end_lineno or node.lineno) - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    found.append(f"{relative}:{node.lineno} {node.name} ({length} lines)")
    return found


def test_no_function_over_sixty_lines_outside_the_renderer() -> None:
    assert _long_functions() == []
