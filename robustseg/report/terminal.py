"""The bench matrices printed to the terminal (``robustseg bench`` and ``robustseg show``)."""

from __future__ import annotations

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from robustseg.report.best import MarkedRow, best_per_column, marked_matrix
from robustseg.report.headline import matrix_title
from robustseg.report.masking_panel import (
    DIAGNOSTIC_COLUMNS,
    diagnostic_rows,
    failed_diagnostics,
    failed_messages,
)
from robustseg.report.scores import (
    DATASET_LEVEL,
    dataset_level_attacks,
    score_columns,
    score_rows,
    score_title,
)
from robustseg.report.threats import FAMILY_TITLES, FamilyTable, family_tables, panel_families
from robustseg.rundir.gallery import main_eps
from robustseg.rundir.labels import eps_label, format_value
from robustseg.rundir.results import BenchResults

__all__ = ["green_best", "print_matrices", "print_title"]

_LEVEL_STYLES = {"warning": "bold yellow", "ok": "green"}


def green_best(header: list[str], rows: list[MarkedRow]) -> Table:
    """A table of defense rows, the best value of each column in green."""
    table = Table()
    table.add_column("defense", style="bold")
    for name in header:
        table.add_column(escape(name), justify="right")
    for defense, cells in rows:
        texts = [f"[green]{format_value(v)}[/green]" if b else format_value(v) for v, b in cells]
        table.add_row(escape(defense), *texts)
    return table


def _matrix(results: BenchResults, model: str, attack: str, metric: str) -> Table:
    header = [eps_label(eps) for eps in results.eps]
    return green_best(header, marked_matrix(results, model, attack, metric))


def _scores_table(results: BenchResults, model: str, eps: float) -> Table:
    """mIoU beside aAcc, mAcc and the mean per-image mIoU (and SEA's dataset-level worst
    case) at ``eps``, with the clean scores."""
    columns = score_columns(results, model)
    table = Table()
    table.add_column("row", style="bold")
    table.add_column("defense", style="bold")
    for _, title in columns:
        table.add_column(title, justify="right")
    for row, defense, values in score_rows(results, model, eps):
        table.add_row(escape(row), escape(defense), *[format_value(v) for v in values])
    return table


def _family_table(table: FamilyTable) -> Table:
    """A threat family's table, the best of each column in green."""
    marks = best_per_column([row for _, row in table.rows], lower_is_better=table.lower_is_better)
    rows = [
        (defense, list(zip(row, flags, strict=True)))
        for (defense, row), flags in zip(table.rows, marks, strict=True)
    ]
    return green_best(list(table.header), rows)


def print_families(results: BenchResults, console: Console) -> None:
    """One group of tables per threat family beside L-p (universal, patch, corruption,
    certified)."""
    for family in panel_families(results):
        tables = [t for m in results.models for t in family_tables(results, m, family)]
        if tables:
            console.print(f"[bold]{escape(FAMILY_TITLES[family])}[/bold]")
        for table in tables:
            print_title(console, table.title)
            console.print(_family_table(table))


def print_title(console: Console, title: str) -> None:
    """A table's title on its own line (a title inside a narrow table would wrap)."""
    console.print(f"[italic]{escape(title)}[/italic]")


def _print_checks(results: BenchResults, console: Console) -> None:
    """The sanity findings, the diagnostics table and a red line per failed diagnostic (the
    sanity warning that repeats a failed diagnostic is that red line)."""
    repeated = failed_messages(results)
    for finding in results.sanity:
        if finding.level == "warning" and finding.message in repeated:
            continue
        style = _LEVEL_STYLES.get(finding.level, "")
        message = escape(finding.message)
        console.print(f"[{style}]{finding.level}[/{style}]: {message}" if style else message)
    if not results.diagnostics:
        return
    table = Table()
    for name in DIAGNOSTIC_COLUMNS:
        table.add_column(name, justify="right" if "mIoU" in name or name == "eps" else "left")
    for cells, passed, _ in diagnostic_rows(results):
        result = "[green]passed[/green]" if passed else "[bold red]FAILED[/bold red]"
        table.add_row(*map(escape, cells[:-1]), result)
    print_title(console, "Gradient-masking diagnostics")
    console.print(table)
    for sentence in failed_diagnostics(results):
        console.print(f"[bold red]warning: {escape(sentence)}[/bold red]")


def print_matrices(results: BenchResults, console: Console | None = None) -> None:
    """Print each mIoU matrix (the best of a column in green), the scores beside mIoU, the
    sanity checks and the gradient-masking diagnostics.

    The ``worst-case`` matrix is titled as the robust mIoU with the attacks it is the worst
    case of; an attack that recorded a dataset-level worst case (``sea``) gets that matrix
    right after its own. Per model, one table gives aAcc, mAcc and the mean per-image mIoU
    beside mIoU at the main eps (the eps closest to 0.01). Then the tables of each further
    threat family (:func:`print_families`). A failed diagnostic is a red line.

    Args:
        results: the bench results.
        console: where to print (a new :class:`rich.console.Console` by default).
    """
    console = console or Console()
    for model in results.models:
        levels = dataset_level_attacks(results, model)
        for attack in results.attacks:
            print_title(console, matrix_title(results, model, attack))
            console.print(_matrix(results, model, attack, "miou"))
            if attack in levels:
                print_title(
                    console, f"{model} / {attack}: {DATASET_LEVEL[1]} (greedy over its runs)"
                )
                console.print(_matrix(results, model, attack, DATASET_LEVEL[0]))
        eps = main_eps(results.eps)
        if eps is not None and results.cells:
            print_title(console, score_title(results, model, eps))
            console.print(_scores_table(results, model, eps))
    print_families(results, console)
    if not results.complete:
        console.print(f"[yellow]Partial result: {len(results.missing)} cells missing.[/yellow]")
    _print_checks(results, console)
