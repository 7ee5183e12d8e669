"""The tables of the threat families beside L-p (universal, patch, corruption, and the
``certified`` family of :mod:`robustseg.report.certified`), as data.

One list of :class:`FamilyTable` per model, shared by report.html, matrix.md and the
terminal (``robustseg bench``, ``robustseg show``):

- ``universal``: per universal attack, mIoU by eps (clean first);
- ``patch``: per patch attack (each goal) and ``worst-case:patch``, mIoU by area, then the
  obstacle-predicted-free rate by area (where the data has a free-space class);
- ``corruption``: the mean corruption mIoU by severity (and over every severity), mIoU per
  corruption averaged over the severities, and ``worst-case:corruption`` by severity.

The clean mIoU is the first column of every table. The L-p family keeps its own matrices.
"""

from __future__ import annotations

from dataclasses import dataclass

from robustseg.rundir.labels import eps_label
from robustseg.rundir.records import CORRUPTION_WORST, MEAN_CORRUPTION, CellResult
from robustseg.rundir.results import BenchResults

__all__ = [
    "FAMILY_TITLES",
    "FamilyTable",
    "family_tables",
    "panel_families",
    "per_corruption_table",
]

#: How each family's panel is titled.
FAMILY_TITLES = {
    "universal": "Universal perturbations (fitted on the training split)",
    "patch": "Adversarial patches (fitted on the training split)",
    "corruption": "Natural corruptions",
    "certified": "Certified robustness (randomized smoothing, segcertify)",
}
_COLUMN_HEADERS = {"patch": "area {:g}", "corruption": "severity {:g}"}
_RATE = ("obstacle_as_free", "obstacle predicted free")


@dataclass
class FamilyTable:
    """One table of a family panel: defenses as rows.

    Attributes:
        family: the threat family.
        model: the model label.
        attack: the row of the family it shows (or ``"per-corruption"``).
        title: the caption.
        metric: the score shown.
        lower_is_better: whether the smallest value of a column is the best.
        header: the column headers (after ``defense``).
        rows: ``(defense, values)``; ``None`` is a missing cell.
    """

    family: str
    model: str
    attack: str
    title: str
    metric: str
    lower_is_better: bool
    header: list[str]
    rows: list[tuple[str, list[float | None]]]


def _value(cell: CellResult | None, metric: str) -> float | None:
    value = None if cell is None else getattr(cell, metric, None)
    return None if value is None else float(value)


def _column_table(
    results: BenchResults, model: str, family: str, attack: str, metric: str, what: str
) -> FamilyTable:
    """A row of a family by its columns, the clean score first (universal: its eps 0)."""
    columns = results.columns(family)
    template = _COLUMN_HEADERS.get(family)
    header = [eps_label(c) if template is None else template.format(c) for c in columns]
    rows = []
    for defense in results.defenses:
        values = [
            _value(results.family_cell(model, defense, attack, family, c), metric) for c in columns
        ]
        if template is not None:  # universal's columns hold the clean cell already
            values.insert(0, _value(results.clean_cell(model, defense), metric))
        rows.append((defense, values))
    if template is not None:
        header.insert(0, "clean")
    if family == "corruption" and attack == MEAN_CORRUPTION:
        header.append("all severities")
        for defense, values in rows:
            values.append(_value(results.family_cell(model, defense, attack, family, 0.0), metric))
    title = f"{model} / {attack}: {what}; rows: defense, columns: {_axis(family)}"
    return FamilyTable(family, model, attack, title, metric, metric != "miou", header, rows)


def _axis(family: str) -> str:
    return {"patch": "patch area (fraction of the image)", "corruption": "severity"}.get(
        family, "eps (pixel space)"
    )


def per_corruption_table(results: BenchResults, model: str) -> FamilyTable:
    """mIoU under each corruption, the mean over the evaluated severities."""
    names = results.threats.get("corruption", [])
    rows = []
    for defense in results.defenses:
        values: list[float | None] = [_value(results.clean_cell(model, defense), "miou")]
        for name in names:
            scores = [
                _value(results.family_cell(model, defense, name, "corruption", s), "miou")
                for s in results.columns("corruption")
            ]
            present = [v for v in scores if v is not None]
            values.append(sum(present) / len(present) if present and None not in scores else None)
        rows.append((defense, values))
    title = f"{model}: mIoU per corruption (mean over the severities); rows: defense"
    return FamilyTable(
        "corruption", model, "per-corruption", title, "miou", False, ["clean", *names], rows
    )


def _has_rate(results: BenchResults, family: str) -> bool:
    return any(c.obstacle_as_free is not None for c in results.cells if c.family == family)


def panel_families(results: BenchResults) -> list[str]:
    """The families with a panel of their own (every one but ``lp``), in report order:
    ``universal``, ``patch``, ``corruption``, then ``certified`` where it was asked for."""
    from robustseg.report.certified import has_certified

    families = [f for f in results.families if f != "lp"]
    return [*families, "certified"] if has_certified(results) else families


def family_tables(results: BenchResults, model: str, family: str) -> list[FamilyTable]:
    """Every table of ``family``'s panel for ``model`` (none for ``lp``: its matrices are
    the report's own)."""
    if family == "certified":
        from robustseg.report.certified import certified_tables

        return certified_tables(results, model)
    if family == "universal":
        return [
            _column_table(results, model, family, a, "miou", "mIoU")
            for a in results.family_attacks(family)
        ]
    if family == "patch":
        tables = []
        for attack in results.family_attacks(family):
            tables.append(_column_table(results, model, family, attack, "miou", "mIoU"))
            if _has_rate(results, family):
                tables.append(_column_table(results, model, family, attack, *_RATE))
        return tables
    if family == "corruption":
        tables = [
            _column_table(results, model, family, MEAN_CORRUPTION, "miou", "mean corruption mIoU"),
            per_corruption_table(results, model),
        ]
        if CORRUPTION_WORST in results.family_attacks(family):
            what = "mIoU, per image the worst corruption"
            tables.append(_column_table(results, model, family, CORRUPTION_WORST, "miou", what))
        return tables
    return []
