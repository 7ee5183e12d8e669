"""Names in natural order, and the "Did you mean ...?" error of an unknown name."""

from __future__ import annotations

import difflib
import re
from collections.abc import Iterable
from typing import Any

from robustseg.errors import UnknownNameError

__all__ = ["natural_key", "unknown_name"]


def natural_key(name: str) -> list[Any]:
    """The sort key that puts ``"b10"`` after ``"b2"``, as timm's ``list_models`` does.

    Example:
        >>> sorted(["b10", "b2", "a"], key=natural_key)
        ['a', 'b2', 'b10']
    """
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def unknown_name(singular: str, name: str, names: Iterable[str]) -> UnknownNameError:
    """The error for an unknown ``name``, suggesting the closest of ``names``.

    Args:
        singular: what the registry holds, as messages name it (``"attack"``).
        name: the name asked for.
        names: the registered names.

    Returns:
        ``Unknown attack 'pdg'. Did you mean 'pgd'?``, or without a close name the error
        with every available name as its hint.
    """
    known = list(names)
    lowered = {n.lower(): n for n in known}
    close = difflib.get_close_matches(name.lower(), list(lowered), n=3, cutoff=0.6)
    if close:
        quoted = " or ".join(f"'{lowered[c]}'" for c in close)
        return UnknownNameError(f"Unknown {singular} '{name}'. Did you mean {quoted}?")
    return UnknownNameError(
        f"Unknown {singular} '{name}'",
        hint=f"available: {', '.join(sorted(known, key=natural_key)) or '(none)'}",
    )
