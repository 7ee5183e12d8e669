"""The tables of the ``certified`` family (config key ``certify``), as data.

Shared by report.html, matrix.md and the terminal (``robustseg bench``, ``robustseg show``),
per model and sigma, defenses as rows and the L2 radii as columns:

- certified mIoU (abstained pixels count as wrong), after the clean mIoU of the base model
  and the smoothed model's plain mIoU;
- the certified obstacle-as-free rate (obstacle pixels certified as free: lower is better),
  where the data has a free-space class;
- the abstain rate.

Every value is a lower bound on what the smoothed model keeps under any L2 perturbation of
that radius (with probability ``1 - alpha`` per image), not an attacked score: docs/certify.md.
"""

from __future__ import annotations

from robustseg.report.threats import FamilyTable
from robustseg.rundir.results import BenchResults

__all__ = ["CERTIFIED_TITLE", "certified_tables", "has_certified", "radius_label"]

#: The title of the certified family's panel and sections.
CERTIFIED_TITLE = "Certified robustness (randomized smoothing, segcertify)"
#: ``(metric, what, lower is better)`` of each table after the certified mIoU.
_RATES = (
    ("certified_obstacle_as_free", "certified obstacle-as-free rate", True),
    ("abstain_rate", "abstain rate", True),
)


def radius_label(radius: float) -> str:
    """The column header of a radius.

    Example:
        >>> radius_label(0.12)
        'R=0.12'
    """
    return f"R={radius:g}"


def has_certified(results: BenchResults) -> bool:
    """Whether the results have a certified family (a ``certify`` table or records)."""
    return bool(results.certified_sigmas or results.certified)


def _settings(results: BenchResults) -> str:
    table = results.certify or {}
    keys = ("n0", "n", "alpha", "correction")
    return ", ".join(
        f"{k} {table[k]:g}" if k != "correction" else f"{table[k]}" for k in keys if k in table
    )


def _values(results: BenchResults, model: str, defense: str, sigma: float, metric: str) -> list:
    out: list[float | None] = []
    for radius in results.radii:
        cell = results.certified_cell(model, defense, sigma, radius)
        value = None if cell is None else getattr(cell, metric)
        out.append(None if value is None else float(value))
    return out


def _miou_table(results: BenchResults, model: str, sigma: float) -> FamilyTable:
    rows = []
    for defense in results.defenses:
        clean = results.clean_cell(model, defense)
        first = next(
            (c for r in results.radii if (c := results.certified_cell(model, defense, sigma, r))),
            None,
        )
        rows.append(
            (
                defense,
                [
                    None if clean is None else clean.miou,
                    None if first is None else first.smoothed_miou,
                    *_values(results, model, defense, sigma, "certified_miou"),
                ],
            )
        )
    header = ["clean", "smoothed", *[radius_label(r) for r in results.radii]]
    title = (
        f"{model} / sigma={sigma:g} ({_settings(results)}): certified mIoU (abstained pixels "
        "count as wrong); rows: defense, columns: L2 radius (pixel space)"
    )
    return FamilyTable(
        "certified", model, f"sigma={sigma:g}", title, "certified_miou", False, header, rows
    )


def certified_tables(results: BenchResults, model: str) -> list[FamilyTable]:
    """Every certified table of ``model``: per sigma, the certified mIoU, the certified
    obstacle-as-free rate (with a free-space class) and the abstain rate by radius."""
    tables = []
    for sigma in results.certified_sigmas:
        tables.append(_miou_table(results, model, sigma))
        for metric, what, lower in _RATES:
            if metric == "certified_obstacle_as_free" and not any(
                c.certified_obstacle_as_free is not None for c in results.certified
            ):
                continue
            rows = [(d, _values(results, model, d, sigma, metric)) for d in results.defenses]
            title = f"{model} / sigma={sigma:g}: {what}; rows: defense, columns: L2 radius"
            header = [radius_label(r) for r in results.radii]
            tables.append(
                FamilyTable(
                    "certified", model, f"sigma={sigma:g}", title, metric, lower, header, rows
                )
            )
    return tables
