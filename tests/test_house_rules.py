"""House rules that keep robustseg/ readable, checked on every run."""

from __future__ import annotations

import ast
from pathlib import Path

import robustseg

PACKAGE = Path(robustseg.__file__).resolve().parent
MAX_FUNCTION_LINES = 60


def _long_functions() -> list[str]:
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        relative = path.relative_to(PACKAGE).as_posix()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = (node.end_lineno or node.lineno) - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    found.append(f"{relative}:{node.lineno} {node.name} ({length} lines)")
    return found


def test_no_function_over_sixty_lines() -> None:
    assert _long_functions() == []
