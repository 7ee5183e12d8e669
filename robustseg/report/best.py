"""The best value of each column of a matrix: one rule for every table of the report."""

from __future__ import annotations

import math
from collections.abc import Sequence

from robustseg.rundir.results import BenchResults

__all__ = ["MarkedRow", "best_per_column", "marked_matrix"]

_DATASET_LEVEL = "dataset_level_miou"

#: ``(defense, [(value, best in its column), ...])``: one row of a matrix, best marked.
MarkedRow = tuple[str, list[tuple[float | None, bool]]]


def best_per_column(
    values: Sequence[Sequence[float | None]], *, lower_is_better: bool = False
) -> list[list[bool]]:
    """Mark the best value of every column (ties are all marked).

    Missing (``None``) and undefined (NaN) values are never the best; a column without a
    defined value marks nothing.

    Args:
        values: the matrix, ``values[row][column]``; rows of equal length.
        lower_is_better: the smallest value is the best (error rates) instead of the largest.

    Returns:
        ``marks[row][column]``: whether that value is the best of its column.

    Example:
        >>> best_per_column([[0.5, None], [0.7, 0.2]])
        [[False, False], [True, True]]
    """
    marks = [[False] * len(row) for row in values]
    for column, cells in enumerate(zip(*values, strict=True)):
        present = [v for v in cells if v is not None and not math.isnan(v)]
        if not present:
            continue
        top = min(present) if lower_is_better else max(present)
        for row, value in enumerate(cells):
            marks[row][column] = value is not None and value == top
    return marks


def marked_matrix(
    results: BenchResults,
    model: str,
    attack: str,
    metric: str = "miou",
    *,
    lower_is_better: bool = False,
) -> list[MarkedRow]:
    """The defense-by-eps matrix of one model and attack, the best of each column marked.

    Args:
        results: the bench results.
        model: a model label.
        attack: an attack row (``worst-case`` included).
        metric: a :class:`~robustseg.rundir.records.CellResult` score (``miou``,
            ``obstacle_as_free``, ...).
        lower_is_better: mark the smallest value of each column instead of the largest.

    Returns:
        One :data:`MarkedRow` per defense, in config order; ``None`` values are missing cells.
        For ``dataset_level_miou`` the clean (eps 0) column holds the clean mIoU (no attack:
        no run to choose from).
    """
    rows, eps_list, values = results.matrix(model, attack, metric)
    if metric == _DATASET_LEVEL:
        clean = results.matrix(model, attack)[2]
        values = [
            [c if e == 0 else v for v, c, e in zip(row, crow, eps_list, strict=True)]
            for row, crow in zip(values, clean, strict=True)
        ]
    marks = best_per_column(values, lower_is_better=lower_is_better)
    return [
        (defense, list(zip(row, flags, strict=True)))
        for defense, row, flags in zip(rows, values, marks, strict=True)
    ]
