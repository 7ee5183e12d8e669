"""Tables of the HTML report as plain data for the template (no markup is built here)."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from robustseg.report import plots
from robustseg.report.best import best_per_column, marked_matrix
from robustseg.report.threats import FamilyTable
from robustseg.rundir.labels import eps_label
from robustseg.rundir.results import BenchResults


@dataclass
class ValueCell:
    """One value of a matrix: its text, CSS classes, inline colours and whether it is best."""

    text: str
    css: str
    style: str = ""
    title: str = ""
    best: bool = False


@dataclass
class MatrixTable:
    """One defense-by-eps matrix of one model and attack."""

    caption: str
    kind: str
    model: str
    attack: str
    header: list[str]
    rows: list[tuple[str, list[ValueCell]]]


def _cell(value: float | None, best: bool, lower_is_better: bool, colours: bool) -> ValueCell:
    if value is None:
        return ValueCell("missing", "num missing")
    if math.isnan(value):
        return ValueCell("nan", "num undefined", title="undefined (no such pixels)")
    style = ""
    if colours:
        background, text = plots.cell_colours(1.0 - value if lower_is_better else value)
        style = f"background-color:{background};color:{text}"
    css = "num scaled best" if best else "num scaled"
    return ValueCell(f"{value:.3f}", css, style=style, best=best)


def matrix_table(
    results: BenchResults,
    model: str,
    attack: str,
    caption: str,
    *,
    metric: str = "miou",
    kind: str | None = None,
    lower_is_better: bool = False,
    colours: bool = True,
) -> MatrixTable:
    """The matrix of ``metric`` for (``model``, ``attack``), best of each column marked.

    Args:
        results: the bench results.
        model: the model label.
        attack: the attack row.
        caption: the table caption.
        metric: the cell score shown.
        kind: the CSS class naming the table (``metric`` by default, ``robust`` for the
            headline matrix).
        lower_is_better: the smallest value of a column is the best (error rates).
        colours: colour the cells on the colormap (needs matplotlib).

    Returns:
        The table.
    """
    rows = [
        (defense, [_cell(v, best, lower_is_better, colours) for v, best in cells])
        for defense, cells in marked_matrix(
            results, model, attack, metric, lower_is_better=lower_is_better
        )
    ]
    header = [eps_label(e) for e in results.eps]
    return MatrixTable(caption, kind or metric, model, attack, header, rows)


def family_matrix_table(table: FamilyTable, *, colours: bool = True) -> MatrixTable:
    """A :class:`~robustseg.report.threats.FamilyTable` as a matrix of the page, the best
    of each column marked (CSS class ``family-<family> <metric>``)."""
    lower = table.lower_is_better
    marks = best_per_column([values for _, values in table.rows], lower_is_better=lower)
    rows = [
        (defense, [_cell(v, best, lower, colours) for v, best in zip(values, flags, strict=True)])
        for (defense, values), flags in zip(table.rows, marks, strict=True)
    ]
    kind = f"family-{table.family} {table.metric}"
    return MatrixTable(table.title, kind, table.model, table.attack, table.header, rows)


def _format(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (dict, list, tuple)):
        return json.dumps(value, sort_keys=True, default=str)
    return "–" if value is None else str(value)


def key_values(rows: Iterable[tuple[str, Any]]) -> list[tuple[str, str]]:
    """``(key, value)`` rows with the values as text (JSON for dicts and lists)."""
    return [(str(key), _format(value)) for key, value in rows]
