"""Every published results table names where it was measured: the commit, the processor,
the command and the tolerance to expect (``Reproduce:`` lines from benchmarks/reproduce.py,
``Measured:`` lines written by hand).

A table's provenance line lies in its section (between two headings) or, for a table in a
block a benchmark script generates (``<!-- ... begin ... -->`` to ``<!-- ... end -->``),
right after the block: one line for every table of the block.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
#: The documents that publish measured results.
DOCUMENTS = ("README.md", "docs/results.md", "docs/study-hidden.md")
PROVENANCE = re.compile(r"^(Reproduce|Measured):")
_RULE = re.compile(r"^\|[-: |]+\|\s*$")


def _units(lines: list[str]) -> list[tuple[int, list[str]]]:
    """``(first line, lines)`` of each section, a generated block and what follows it (up to
    the next heading) counting as one unit."""
    units: list[tuple[int, list[str]]] = []
    start, in_block = 0, False
    for i, line in enumerate(lines):
        if line.startswith("<!--") and " begin" in line:
            in_block = True
        elif line.startswith("<!--") and line.rstrip().endswith("end -->"):
            in_block = False
        elif line.startswith("#") and not in_block and i > start:
            units.append((start, lines[start:i]))
            start = i
    units.append((start, lines[start:]))
    return units


def _in_code(lines: list[str]) -> list[bool]:
    inside, flags = False, []
    for line in lines:
        if line.startswith("```"):
            inside = not inside
        flags.append(inside)
    return flags


@pytest.mark.parametrize("document", DOCUMENTS)
def test_every_results_table_names_its_provenance(document: str) -> None:
    lines = (ROOT / document).read_text(encoding="utf-8").splitlines()
    code = _in_code(lines)
    missing = []
    for start, unit in _units([("" if code[i] else line) for i, line in enumerate(lines)]):
        tables = [start + i for i, line in enumerate(unit) if _RULE.match(line)]
        if not tables:
            continue
        facts = [line for line in unit if PROVENANCE.match(line)]
        ok = [line for line in facts if "commit" in line and "tolerance" in line]
        if not ok:
            missing.append(f"{document}:{tables[0]} ({lines[tables[0] - 1][:60]})")
    assert missing == [], "tables without a Reproduce:/Measured: line naming commit and tolerance"


def test_a_table_without_provenance_is_found() -> None:
    text = (
        "# T\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n## U\n\n| c |\n|---|\n| 3 |\n\n"
        "Measured: commit `abc1234`, x86_64, `cmd`, tolerance 0.01.\n"
    )
    units = [u for u in _units(text.splitlines()) if any(_RULE.match(x) for x in u[1])]
    assert [any(PROVENANCE.match(x) for x in unit) for _, unit in units] == [False, True]
