"""The bench matrices as text files: ``matrix.md`` (Markdown tables) and ``matrix.csv``."""

from __future__ import annotations

import csv
import io

from robustseg.report.best import best_per_column, marked_matrix
from robustseg.report.headline import headline, matrix_title
from robustseg.report.masking_panel import (
    DIAGNOSTIC_COLUMNS,
    diagnostic_rows,
    failed_diagnostics,
)
from robustseg.report.model_sources import model_sources
from robustseg.report.overview import defense_means, is_large, shape_line, worst_cells
from robustseg.report.scores import (
    DATASET_LEVEL,
    has_score,
    score_columns,
    score_rows,
    score_title,
)
from robustseg.report.threats import FAMILY_TITLES, FamilyTable, family_tables, panel_families
from robustseg.rundir.gallery import main_eps
from robustseg.rundir.labels import eps_label, format_value
from robustseg.rundir.results import BenchResults

__all__ = ["matrix_csv", "matrix_markdown"]

#: The matrices of ``matrix.md`` after mIoU: ``(metric, title, lower is better)``; each only
#: where a cell of the model and attack has it.
_METRICS = (
    (DATASET_LEVEL[0], DATASET_LEVEL[1] + " (greedy over the attack's runs)", False),
    ("obstacle_as_free", "obstacle predicted free", True),
)


def matrix_csv(results: BenchResults) -> str:
    """Every mIoU matrix as CSV: ``model, attack, defense`` then one column per eps.

    Args:
        results: the bench results.

    Returns:
        The CSV text (values with 6 decimals, empty where a cell is missing).
    """
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["model", "attack", "defense", *[f"eps={e:g}" for e in results.eps]])
    for model in results.models:
        for attack in results.attacks:
            rows, _, values = results.matrix(model, attack)
            for defense, row in zip(rows, values, strict=True):
                writer.writerow(
                    [model, attack, defense, *["" if v is None else f"{v:.6f}" for v in row]]
                )
    return buffer.getvalue()


def _rows(header: list[str], rows: list[list[str]], aligns: list[str]) -> list[str]:
    """A Markdown table: the header, the alignment row (``---`` / ``---:``), the rows."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(aligns) + "|"]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def _right(left: int, count: int) -> list[str]:
    return ["---"] * left + ["---:"] * count


def _bold_best(defense: str, cells: list[tuple[float | None, bool]]) -> list[str]:
    return [defense, *[f"**{format_value(v)}**" if best else format_value(v) for v, best in cells]]


def _table(results: BenchResults, model: str, attack: str, level: str = "##") -> list[str]:
    """The mIoU matrix of (model, attack), then each further score's matrix that applies."""
    tables = [("miou", matrix_title(results, model, attack), False)]
    for metric, title, lower in _METRICS:
        if has_score(results, metric, model, attack):
            tables.append((metric, f"{model} / {attack}: {title}", lower))
    lines: list[str] = []
    header = ["defense", *map(eps_label, results.eps)]
    for metric, title, lower in tables:
        rows = marked_matrix(results, model, attack, metric, lower_is_better=lower)
        body = [_bold_best(defense, cells) for defense, cells in rows]
        lines += ["", f"{level} {title}", "", *_rows(header, body, _right(1, len(results.eps)))]
    return lines


def _scores(results: BenchResults, model: str, level: str = "##") -> list[str]:
    """mIoU beside aAcc, mAcc and the mean per-image mIoU at the main eps, clean rows first."""
    eps = main_eps(results.eps)
    if eps is None or not results.cells:
        return []
    columns = [title for _, title in score_columns(results, model)]
    body = [[r, d, *map(format_value, v)] for r, d, v in score_rows(results, model, eps)]
    aligns = _right(2, len(columns))
    return [
        "",
        f"{level} {score_title(results, model, eps)}",
        "",
        *_rows(["row", "defense", *columns], body, aligns),
    ]


def _family_table(table: FamilyTable) -> list[str]:
    """One table of a threat family, the best of each column bold."""
    marks = best_per_column([row for _, row in table.rows], lower_is_better=table.lower_is_better)
    body = [
        _bold_best(defense, list(zip(row, flags, strict=True)))
        for (defense, row), flags in zip(table.rows, marks, strict=True)
    ]
    aligns = _right(1, len(table.header))
    return ["", f"### {table.title}", "", *_rows(["defense", *table.header], body, aligns)]


def _families(results: BenchResults) -> list[str]:
    """A section per threat family beside L-p (universal, patch, corruption, certified)."""
    lines: list[str] = []
    for family in panel_families(results):
        tables = [t for m in results.models for t in family_tables(results, m, family)]
        if tables:
            lines += ["", f"## {FAMILY_TITLES[family]}"]
            lines += [line for table in tables for line in _family_table(table)]
    return lines


def _checks(results: BenchResults) -> list[str]:
    """The sanity checks (a warning in bold) and the gradient-masking diagnostics table."""
    lines = ["", "## Sanity checks", ""]
    lines += [
        f"- **warning: {f.message}**" if f.level == "warning" else f"- {f.level}: {f.message}"
        for f in results.sanity
    ]
    if results.diagnostics:
        body = [
            [*cells[:-1], cells[-1] if passed else f"**{cells[-1]}**", message]
            for cells, passed, message in diagnostic_rows(results)
        ]
        aligns = [*_right(3, 3), "---", "---"]
        lines += ["", "## Gradient-masking diagnostics", ""]
        lines += _rows([*DIAGNOSTIC_COLUMNS, "message"], body, aligns)
    return lines


def matrix_markdown(results: BenchResults) -> str:
    """The matrices as Markdown: defenses as rows, eps as columns, the best of a column bold.

    The headline (the most robust defense per model, and a bold warning per failed
    gradient-masking diagnostic) comes first, then per model and attack the mIoU table (the
    ``worst-case`` one titled as the robust mIoU, naming the attacks it is the worst case
    of), the dataset-level worst case where the attack recorded one (``sea``) and, for data
    with a free-space class, the obstacle-predicted-free rates; per model a table of mIoU
    beside aAcc, mAcc and the mean per-image mIoU, clean and at the main eps (the eps
    closest to 0.01); a section per further threat family (universal perturbations by eps,
    patches by area, corruptions by severity and per corruption, certified scores by
    radius); the sanity checks
    (warnings in bold) and the diagnostics table last.

    A large grid (:func:`~robustseg.report.overview.is_large`) gets, after the headline, a
    table of contents, a summary (its shape, the mean per defense, the worst cells) and one
    section per model and per further threat family; every table is still there.

    Args:
        results: the bench results.

    Returns:
        The Markdown text.
    """
    lines = _intro(results)
    if is_large(results):
        return "\n".join([*lines, *sectioned(results), *_checks(results), ""])
    for model in results.models:
        for attack in results.attacks:
            lines += _table(results, model, attack)
        lines += _scores(results, model)
    lines += _families(results)
    lines += [*_checks(results), ""]
    return "\n".join(lines)


def _intro(results: BenchResults) -> list[str]:
    """The title, the run in one line, the partial-run note, the headlines and warnings."""
    cfg = results.config
    lines = [
        "# robustseg bench results",
        "",
        f"Dataset `{cfg['dataset']}` ({cfg['test_split']} split), image size "
        f"{cfg['image_size']}, seed {cfg['seed']}, config hash `{results.config_hash}`.",
    ]
    sources = model_sources(results)
    if sources:
        lines += ["", "Model sources (gradients, scoring, parity):", ""]
        lines += [f"- `{model}`: {line}" for model, line in sources]
    if not results.complete:
        lines.append(f"\n**Partial run**: {len(results.missing)} cells missing.")
    lines += ["", *[headline(results, model) for model in results.models]]
    lines += [f"\n**Warning: {sentence}**" for sentence in failed_diagnostics(results)]
    return lines


def sectioned(results: BenchResults) -> list[str]:
    """The body of a large grid's matrix.md: a table of contents, the summary (the grid's
    shape, the mean per defense, the worst cells), one section per model with every one of
    its tables, one section per further threat family (the checks follow)."""
    sections = [
        ("Summary", []),
        *[(f"Model {m}", _model_titles(results, m)) for m in results.models],
    ]
    sections += [(FAMILY_TITLES[f], []) for f in panel_families(results)]
    sections.append(("Sanity checks", []))
    lines = ["", "## Contents", ""]
    for title, subtitles in sections:
        lines.append(f"- [{title}](#{_slug(title)})")
        lines += [f"  - [{sub}](#{_slug(sub)})" for sub in subtitles]
    lines += ["", "## Summary", "", shape_line(results) + ".", "", *_means(results)]
    lines += _worst(results)
    for model in results.models:
        lines += ["", f"## Model {model}"]
        for attack in results.attacks:
            lines += _table(results, model, attack, level="###")
        lines += _scores(results, model, level="###")
    return lines + _families(results)


def _model_titles(results: BenchResults, model: str) -> list[str]:
    return [matrix_title(results, model, attack) for attack in results.attacks]


def _slug(title: str) -> str:
    """The anchor a Markdown renderer (GitHub's rule) gives a heading."""
    kept = "".join(ch for ch in title.lower() if ch.isalnum() or ch in " -_")
    return kept.replace(" ", "-")


def _means(results: BenchResults) -> list[str]:
    means = defense_means(results)
    body = [[d, *map(format_value, values)] for d, values in means.rows]
    header = ["defense", *means.header]
    lines = ["Mean mIoU per defense, over the models:", ""]
    return lines + _rows(header, body, _right(1, len(means.header)))


def _worst(results: BenchResults) -> list[str]:
    cells = worst_cells(results)
    if not cells:
        return []
    body = [
        [f"`{c.key}`", format_value(c.miou), format_value(c.clean), format_value(c.drop)]
        for c in cells
    ]
    lines = ["", f"The {len(cells)} attacked cells of lowest mIoU:", ""]
    return lines + _rows(["cell", "mIoU", "clean", "drop"], body, _right(1, 3))
