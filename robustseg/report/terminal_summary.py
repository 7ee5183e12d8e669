"""The terminal summary of a large grid (``robustseg show`` and ``robustseg bench``).

What fits on a few screens: the grid's shape, the headline per model, each model's robust
matrix (eps columns thinned to the terminal's width, clean, the main eps and the largest
always kept), the mean per defense, the worst cells, and the sanity checks grouped (the
first few of each check, then how many more). Every table stays one option away:
``robustseg show DIR --all`` prints all of them, ``--model/--defense/--attack`` a part.
"""

from __future__ import annotations

from collections import defaultdict

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from robustseg.report.best import marked_matrix
from robustseg.report.headline import headline, matrix_title, robust_attack
from robustseg.report.masking_panel import diagnostic_rows, failed_diagnostics, failed_messages
from robustseg.report.overview import (
    defense_means,
    eps_columns,
    is_large,
    shape_line,
    worst_cells,
)
from robustseg.report.terminal import green_best, print_matrices, print_title
from robustseg.rundir.labels import eps_label, format_value
from robustseg.rundir.records import SanityFinding
from robustseg.rundir.results import BenchResults

__all__ = ["SHOW_ALL_HINT", "print_results", "print_summary"]

#: How to see what the summary leaves out (``robustseg bench`` names its own --out).
SHOW_ALL_HINT = (
    "A large grid: this is its summary. `robustseg show DIR --all` prints every table; "
    "`--model`, `--defense`, `--attack` print a part; matrix.md and matrix.csv hold them all."
)
#: The findings of one sanity check printed before "... and N more".
_FINDINGS_SHOWN = 3
#: Terminal columns of one value column (``0.812`` and padding).
_COLUMN_WIDTH = 9


def _robust_matrix(results: BenchResults, model: str, attack: str, width: int) -> Table:
    """The robust matrix of ``model`` with as many eps columns as fit ``width``."""
    label_width = max([len("defense"), *map(len, results.defenses)]) + 4
    fits = max(3, (width - label_width) // _COLUMN_WIDTH)
    shown = eps_columns(results.eps, fits)
    rows = [
        (defense, [cells[i] for i in shown])
        for defense, cells in marked_matrix(results, model, attack)
    ]
    table = green_best([eps_label(results.eps[i]) for i in shown], rows)
    table.columns[0].overflow = "fold"  # a label is never cut
    return table


def _print_robust(results: BenchResults, console: Console) -> None:
    attack = robust_attack(results)
    if attack is None:
        return
    for model in results.models:
        table = _robust_matrix(results, model, attack, console.width)
        hidden = len(results.eps) - (len(table.columns) - 1)
        note = f" ({hidden} of {len(results.eps)} eps columns hidden to fit)" if hidden else ""
        print_title(console, matrix_title(results, model, attack) + note)
        console.print(table)


def _print_means(results: BenchResults, console: Console) -> None:
    means = defense_means(results)
    print_title(console, "Mean mIoU per defense, over the models")
    table = Table()
    table.add_column("defense", style="bold", overflow="fold")  # a label is never cut
    for name in means.header:
        table.add_column(escape(name), justify="right")
    for defense, values in means.rows:
        table.add_row(escape(defense), *map(format_value, values))
    console.print(table)


def _print_worst(results: BenchResults, console: Console) -> None:
    cells = worst_cells(results)
    if not cells:
        return
    print_title(console, f"The {len(cells)} attacked cells of lowest mIoU")
    table = Table()
    for name in ("cell (model/defense/attack/column)", "mIoU", "clean", "drop"):
        left = name.startswith("cell")
        table.add_column(name, justify="left" if left else "right", overflow="fold")
    for cell in cells:
        table.add_row(
            escape(cell.key),
            format_value(cell.miou),
            format_value(cell.clean),
            format_value(cell.drop),
        )
    console.print(table)


def _print_findings(findings: list[SanityFinding], console: Console) -> None:
    """The sanity findings, grouped by level and check: the first few, then a count."""
    groups: dict[tuple[str, str], list[SanityFinding]] = defaultdict(list)
    for finding in findings:
        groups[(finding.level, finding.check)].append(finding)
    for (level, check), group in groups.items():
        style = "bold yellow" if level == "warning" else "green" if level == "ok" else ""
        for finding in group[:_FINDINGS_SHOWN]:
            line = f"{level}: {escape(finding.message)}"
            console.print(f"[{style}]{line}[/{style}]" if style else line)
        if len(group) > _FINDINGS_SHOWN:
            more = len(group) - _FINDINGS_SHOWN
            console.print(f"... and {more} more {level} findings of the {check} check")


def _print_diagnostics(results: BenchResults, console: Console) -> None:
    """How many diagnostics passed; the failed ones in red."""
    if not results.diagnostics:
        return
    passed = sum(1 for _, ok, _ in diagnostic_rows(results) if ok)
    console.print(f"Gradient-masking diagnostics: {passed} of {len(results.diagnostics)} passed")
    for sentence in failed_diagnostics(results):
        console.print(f"[bold red]warning: {escape(sentence)}[/bold red]")


def print_summary(results: BenchResults, console: Console, *, hint: str = SHOW_ALL_HINT) -> None:
    """Print the summary of a large grid (see the module docstring).

    Args:
        results: the bench results.
        console: where to print; its width decides how many eps columns are shown.
        hint: the line that says how to see everything.
    """
    console.print(f"[bold]{escape(shape_line(results))}[/bold]")
    console.print(escape(hint))
    for model in results.models:
        console.print(escape(headline(results, model)))
    _print_robust(results, console)
    _print_means(results, console)
    _print_worst(results, console)
    if not results.complete:
        console.print(f"[yellow]Partial result: {len(results.missing)} cells missing.[/yellow]")
    repeated = failed_messages(results)  # a failed diagnostic is printed once, in red
    _print_findings([f for f in results.sanity if f.message not in repeated], console)
    _print_diagnostics(results, console)


def print_results(
    results: BenchResults,
    console: Console | None = None,
    *,
    full: bool = False,
    hint: str = SHOW_ALL_HINT,
) -> None:
    """Print every table of ``results`` (:func:`~robustseg.report.print_matrices`), or the
    summary of a large grid (:func:`print_summary`) unless ``full``.

    Args:
        results: the bench results.
        console: where to print (a new :class:`rich.console.Console` by default).
        full: every table, whatever the size of the grid.
        hint: the summary's line on how to see everything.
    """
    console = console or Console()
    if full or not is_large(results):
        print_matrices(results, console)
    else:
        print_summary(results, console, hint=hint)
