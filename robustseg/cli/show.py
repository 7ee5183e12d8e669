"""``robustseg show DIR [DIR2]``: print a finished or partial bench result again.

One directory: its matrices (the ``worst-case`` one as the robust mIoU, naming the attacks it
is the worst case of), aAcc / mAcc / mean per-image mIoU beside mIoU, one group of tables per
further threat family (universal by eps, patches by area, corruptions by severity), the
sanity checks and the gradient-masking diagnostics, as ``robustseg bench`` prints them. Two:
the L-p mIoU matrices side by side with their difference, and the failed checks of each.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from robustseg.bench.results import BenchResults, eps_label, format_value


def show(
    directory: Annotated[
        Path, typer.Argument(help="A bench --out directory, or its results.json.")
    ],
    other: Annotated[
        Path | None, typer.Argument(help="A second directory to compare with (side by side).")
    ] = None,
) -> None:
    """Print the matrices of a bench result; with two directories, the difference."""
    from robustseg.report import print_matrices
    from robustseg.report.diagnostics import warning_messages
    from robustseg.report.headline import matrix_title

    results = BenchResults.load(directory)
    if other is None:
        print_matrices(results)
        return
    right = BenchResults.load(other)
    console = Console()
    for model in results.models:
        for attack in results.attacks:
            rows, eps_list, left_values = results.matrix(model, attack)
            title = f"{matrix_title(results, model, attack)}  {directory} | {other} (diff)"
            table = Table(title=escape(title))
            table.add_column("defense", style="bold")
            for eps in eps_list:
                table.add_column(eps_label(eps), justify="right")
            for defense, row in zip(rows, left_values, strict=True):
                cells = []
                for eps, value in zip(eps_list, row, strict=True):
                    match = right.cell(model, defense, attack, eps)
                    theirs = None if match is None else match.miou
                    diff = "" if value is None or theirs is None else f" ({theirs - value:+.3f})"
                    cells.append(f"{format_value(value)} | {format_value(theirs)}{diff}")
                table.add_row(escape(defense), *cells)
            console.print(table)
    for where, res in ((directory, results), (other, right)):
        for message in warning_messages(res):
            console.print(f"[bold red]warning ({escape(str(where))}): {escape(message)}[/bold red]")


def register(app: typer.Typer) -> None:
    """Add the command to the root app."""
    app.command("show")(show)
