"""How results are labelled in every report and table: eps headers, scores, component labels."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

__all__ = ["eps_label", "format_value", "label_list"]


def format_value(value: float | None, digits: int = 3) -> str:
    """A score for tables: ``0.812``, ``-`` for missing, ``nan`` for undefined.

    Example:
        >>> format_value(0.81234), format_value(None), format_value(float("nan"))
        ('0.812', '-', 'nan')
    """
    if value is None:
        return "-"
    if math.isnan(value):
        return "nan"
    return f"{value:.{digits}f}"


def eps_label(eps: float) -> str:
    """Column header of an eps (``clean`` for 0)."""
    return "clean" if eps == 0 else f"{eps:g}"


def label_list(items: Sequence[dict[str, Any]]) -> list[str]:
    """Labels of component dicts."""
    return [i["label"] for i in items]
