"""Generated blocks of the docs: the text between two marker lines, rewritten by a script."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from robustseg._atomic import atomic_write_text, json_text


def replace_block(doc: Path, begin: str, end: str, content: str) -> bool:
    """Put ``content`` between the lines ``begin`` and ``end`` of ``doc`` (atomically).

    Returns:
        Whether the markers were there (the file is left alone when they are not).
    """
    text = doc.read_text(encoding="utf-8") if doc.exists() else ""
    if begin not in text or end not in text:
        return False
    head, rest = text.split(begin, 1)
    tail = rest.split(end, 1)[1]
    atomic_write_text(doc, f"{head}{begin}\n\n{content}\n{end}{tail}")
    return True


def require_runs(root: Path, first: str) -> None:
    """Exit with a message unless some run under ``root`` has a ``results.json``.

    A report with no runs must never overwrite the committed results with nothing;
    ``first`` says what to run first (e.g. ``"run the study first"``).
    """
    if not any(root.glob("*/results.json")):
        sys.exit(f"no runs under {root}: {first} (the committed results stay)")


def publish(
    summary: dict[str, Any], results: Path, tables: str, doc: Path, markers: tuple[str, str]
) -> None:
    """Write a study's ``summary`` to ``results`` and its ``tables`` into ``doc``, and print them.

    Both files are written atomically, the JSON as robustseg writes results (sorted keys, so
    a rerun that measured the same numbers leaves it byte for byte unchanged); ``markers``
    are the ``(begin, end)`` lines around the generated block of ``doc``.
    """
    results.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(results, json_text(summary, indent=1) + "\n")
    replace_block(doc, *markers, tables)
    print(tables)
