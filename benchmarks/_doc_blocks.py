"""Generated blocks of the docs: the text between two marker lines, rewritten by a script."""

from __future__ import annotations

from pathlib import Path


def replace_block(doc: Path, begin: str, end: str, content: str) -> bool:
    """Put ``content`` between the lines ``begin`` and ``end`` of ``doc``.

    Returns:
        Whether the markers were there (the file is left alone when they are not).
    """
    text = doc.read_text(encoding="utf-8") if doc.exists() else ""
    if begin not in text or end not in text:
        return False
    head, rest = text.split(begin, 1)
    tail = rest.split(end, 1)[1]
    doc.write_text(f"{head}{begin}\n\n{content}\n{end}{tail}", encoding="utf-8")
    return True
