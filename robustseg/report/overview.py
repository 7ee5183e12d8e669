"""The overview of a large grid, as data: when a grid is large, its shape, a mean per
defense, the worst cells, and which eps columns fit a width.

A grid is *large* when printing every table of it (``robustseg show --all``) would take
more than :data:`FULL_LINES_LIMIT` lines. The terminal (``robustseg show``, ``robustseg
bench``), matrix.md, the plots and report.html then lead with this overview and summarise
or collapse the rest; a smaller grid is rendered in full, as it always was. Nothing is left
out of the files: matrix.md and matrix.csv keep every table, report.html keeps every table
(in collapsed sections), and ``robustseg show --all`` prints every one.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass

from robustseg.report.headline import robust_attack
from robustseg.rundir.gallery import main_eps
from robustseg.rundir.records import (
    CORRUPTION_WORST,
    MEAN_CORRUPTION,
    PATCH_WORST,
    WORST_CASE,
    CellResult,
)
from robustseg.rundir.results import BenchResults

__all__ = [
    "FULL_LINES_LIMIT",
    "DefenseMeans",
    "WorstCell",
    "defense_means",
    "eps_columns",
    "full_lines",
    "is_large",
    "shape_line",
    "worst_cells",
]

#: A grid whose full terminal print is longer than this many lines (a few screens) is large.
FULL_LINES_LIMIT = 200
#: The rows computed from other rows: never a "worst cell" of their own.
_SUMMARY_ROWS = (WORST_CASE, PATCH_WORST, CORRUPTION_WORST, MEAN_CORRUPTION)
#: What the columns of each further family are.
_COLUMN_NAMES = {"universal": "eps", "patch": "areas", "corruption": "severities"}
#: Lines of a printed table besides its rows: its title and four rules.
_TABLE_LINES = 5


def full_lines(results: BenchResults) -> int:
    """About how many lines printing every table of ``results`` takes (from the grid's
    shape, without rendering anything)."""
    defenses = len(results.defenses)
    per_model = len(results.attacks) * (defenses + _TABLE_LINES)
    per_model += (len(results.attacks) + 1) * defenses + _TABLE_LINES  # the scores table
    for family in [f for f in results.families if f != "lp"]:
        tables = len(results.family_attacks(family)) if family != "corruption" else 3
        per_model += tables * (defenses + _TABLE_LINES)
    checks = len(results.sanity) + (len(results.diagnostics) + _TABLE_LINES) * bool(
        results.diagnostics
    )
    return len(results.models) * per_model + checks


def is_large(results: BenchResults) -> bool:
    """Whether ``results`` is a large grid (see the module docstring)."""
    return full_lines(results) > FULL_LINES_LIMIT


def shape_line(results: BenchResults) -> str:
    """``"3 models x 6 defenses x 7 L-p rows (6 attacks + worst-case) x 13 eps; ..."``."""
    lp = [a for a in results.attacks if a != WORST_CASE]
    rows = f"{len(results.attacks)} L-p rows ({len(lp)} attacks + {WORST_CASE})"
    if WORST_CASE not in results.attacks:
        rows = f"{len(lp)} L-p attack{'s' * (len(lp) != 1)}"
    parts = [
        f"{len(results.models)} models x {len(results.defenses)} defenses x {rows} x "
        f"{len(results.eps)} eps"
    ]
    for family in results.families:
        if family != "lp":
            count = len(results.threats.get(family, []))
            columns = f"{len(results.columns(family))} {_COLUMN_NAMES[family]}"
            parts.append(f"{count} {family} attacks x {columns}")
    state = "complete" if results.complete else f"{len(results.missing)} missing"
    return "; ".join(parts) + f": {len(results.cells)} cells ({state})"


@dataclass
class DefenseMeans:
    """Per defense, the mean over the models of a few scores (``None``: no such cell)."""

    header: list[str]
    rows: list[tuple[str, list[float | None]]]


def _mean(values: list[float]) -> float | None:
    present = [v for v in values if not math.isnan(v)]
    return sum(present) / len(present) if present else None


def _columns(results: BenchResults) -> list[tuple[str, str, str, float | None]]:
    """``(header, family, row, column)`` of each mean; row ``*`` = every attack of the
    family, column ``None`` = every column but clean."""
    columns: list[tuple[str, str, str, float | None]] = [("clean", "lp", "clean", 0.0)]
    attack, eps = robust_attack(results), main_eps(results.eps)
    if attack is not None and eps is not None:
        columns.append((f"{attack} @ {eps:g}", "lp", attack, eps))
        columns.append(("L-p mean", "lp", "*", None))
    for family in results.families:
        if family == "corruption":
            columns.append(("corruption mean", family, MEAN_CORRUPTION, 0.0))
        elif family != "lp":
            columns.append((f"{family} mean", family, "*", None))
    return columns


def _matches(cell: CellResult, family: str, row: str, column: float | None) -> bool:
    if row == "clean":
        return cell.kind == "clean"
    if cell.family != family or cell.kind == "clean":
        return False
    if row == "*":
        return cell.attack not in _SUMMARY_ROWS
    return cell.attack == row and column is not None and cell.column == column


def defense_means(results: BenchResults) -> DefenseMeans:
    """Per defense: clean mIoU, the robust row at the main eps, the mean over every L-p
    attack and eps (``L-p mean``), and the mean of each further family (for corruptions the
    ``mean-corruption`` row over every severity), each averaged over the models (a
    training's clean cell counts once)."""
    columns = _columns(results)
    values: dict[tuple[str, int], list[float]] = defaultdict(list)
    seen_clean: set[tuple[str, str]] = set()
    for cell in results.cells:
        for index, (_, family, row, column) in enumerate(columns):
            if not _matches(cell, family, row, column):
                continue
            if row == "clean":
                if (cell.model, cell.defense) in seen_clean:
                    continue
                seen_clean.add((cell.model, cell.defense))
            values[(cell.defense, index)].append(cell.miou)
    rows = [
        (d, [_mean(values.get((d, i), [])) for i in range(len(columns))]) for d in results.defenses
    ]
    return DefenseMeans([c[0] for c in columns], rows)


@dataclass
class WorstCell:
    """An attacked cell with its clean mIoU (``None`` when the clean cell is missing)."""

    key: str
    miou: float
    clean: float | None

    @property
    def drop(self) -> float | None:
        """How much mIoU the attack took from the clean score."""
        return None if self.clean is None else self.clean - self.miou


def worst_cells(results: BenchResults, count: int = 10) -> list[WorstCell]:
    """The ``count`` attacked cells of lowest mIoU (summary rows left out; ties by key)."""
    clean = {(c.model, c.defense): c.miou for c in results.cells if c.kind == "clean"}
    attacked = [
        c
        for c in results.cells
        if c.kind != "clean" and c.attack not in _SUMMARY_ROWS and not math.isnan(c.miou)
    ]
    attacked.sort(key=lambda c: (c.miou, c.key))
    return [WorstCell(c.key, c.miou, clean.get((c.model, c.defense))) for c in attacked[:count]]


def eps_columns(eps: list[float], fits: int) -> list[int]:
    """The indices of the eps columns to show when only ``fits`` (>= 3) fit: clean, the
    main eps and the largest always, then evenly spaced ones, in order."""
    if len(eps) <= fits:
        return list(range(len(eps)))
    main = main_eps(eps)
    keep = {0, len(eps) - 1} | ({eps.index(main)} if main is not None else set())
    step = (len(eps) - 1) / max(1, fits - 1)
    for k in range(fits):
        if len(keep) >= fits:
            break
        keep.add(round(k * step))
    return sorted(keep)
