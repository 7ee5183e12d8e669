"""The scores the report shows beside mIoU: aAcc, mAcc, the mean per-image mIoU, and the
dataset-level worst case of an attack of several runs (SEA), as strong evaluations report them.

mIoU (dataset-level, from one confusion matrix over the test set) stays the headline score;
these come next to it: aAcc weighs pixels, mAcc weighs classes by their recall, the mean
per-image mIoU weighs images, and the dataset-level worst case is SEA's greedy choice, per
image, of the run that lowers the dataset mIoU most (where the attack recorded one).
"""

from __future__ import annotations

import math

from robustseg.rundir.records import CellResult
from robustseg.rundir.results import BenchResults

__all__ = [
    "DATASET_LEVEL",
    "DATASET_LEVEL_COLUMN",
    "EXTRA_SCORES",
    "dataset_level_attacks",
    "has_score",
    "score_columns",
    "score_rows",
    "score_title",
]

#: The scores beside mIoU: ``(CellResult field, title)``.
EXTRA_SCORES = (
    ("pixel_accuracy", "aAcc"),
    ("mean_class_accuracy", "mAcc"),
    ("mean_image_miou", "mean per-image mIoU"),
)
#: SEA's dataset-level worst case: ``(CellResult field, title)``.
DATASET_LEVEL = ("dataset_level_miou", "dataset-level worst case mIoU")
#: Its short title, for a table column.
DATASET_LEVEL_COLUMN = "dataset-level mIoU"


def _defined(value: float | None) -> bool:
    return value is not None and not math.isnan(value)


def has_score(
    results: BenchResults, metric: str, model: str | None = None, attack: str | None = None
) -> bool:
    """Whether any cell (of ``model`` and ``attack``, when given) has a defined ``metric``.

    Without one (no cell finished, or undefined everywhere), its tables are left out.
    """
    return any(
        _defined(getattr(c, metric, None))
        for c in results.cells
        if model in (None, c.model) and attack in (None, c.attack)
    )


def dataset_level_attacks(results: BenchResults, model: str) -> list[str]:
    """The attack rows of ``model`` that recorded a dataset-level worst case (``sea``)."""
    return [
        attack
        for attack in results.attacks
        if any(
            c.model == model and c.attack == attack and c.dataset_level_miou is not None
            for c in results.cells
        )
    ]


def score_columns(results: BenchResults, model: str) -> list[tuple[str, str]]:
    """``(field, title)`` of the scores table of ``model``: mIoU, the extra scores that a cell
    of the model has, and the dataset-level worst case where an attack recorded one."""
    columns = [("miou", "mIoU")]
    columns += [(name, title) for name, title in EXTRA_SCORES if has_score(results, name, model)]
    if dataset_level_attacks(results, model):
        columns.append((DATASET_LEVEL[0], DATASET_LEVEL_COLUMN))
    return columns


def score_title(results: BenchResults, model: str, eps: float) -> str:
    """The title of the scores table: ``"segformer, clean and at eps 0.01: mIoU, aAcc, ..."``."""
    names = ", ".join(title for _, title in score_columns(results, model))
    return f"{model}, clean and at eps {eps:g}: {names}"


def _values(cell: CellResult | None, columns: list[tuple[str, str]]) -> list[float | None]:
    if cell is None:
        return [None] * len(columns)
    return [getattr(cell, name) for name, _ in columns]


def score_rows(
    results: BenchResults, model: str, eps: float
) -> list[tuple[str, str, list[float | None]]]:
    """The scores of ``model`` at ``eps`` beside the clean ones, one row per (row, defense).

    Args:
        results: the bench results.
        model: a model label.
        eps: the attacked eps (the report uses its main eps, the one closest to 0.01).

    Returns:
        ``(row, defense, values)`` with ``values`` in the order of :func:`score_columns`;
        the rows ``clean`` first, then every attack row (``worst-case`` included); ``None``
        where a cell is missing or the score does not apply.
    """
    columns = score_columns(results, model)
    rows: list[tuple[str, str, list[float | None]]] = []
    for defense in results.defenses:
        clean = next(
            (c for a in results.attacks if (c := results.cell(model, defense, a, 0.0))), None
        )
        rows.append(("clean", defense, _values(clean, columns)))
    for attack in results.attacks:
        for defense in results.defenses:
            cell = results.cell(model, defense, attack, eps)
            rows.append((attack, defense, _values(cell, columns)))
    return rows
