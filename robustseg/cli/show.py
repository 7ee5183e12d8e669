"""``robustseg show DIR [DIR2]``: print a finished or partial bench result again.

One directory: a large grid (more tables than fit a few screens) as a summary (its shape,
the headline, each model's robust matrix, the mean per defense, the worst cells, the checks
grouped); ``--all`` or a smaller grid: its matrices (the ``worst-case`` one as the robust
mIoU, naming the attacks it is the worst case of), aAcc / mAcc / mean per-image mIoU beside
mIoU, one group of tables per further threat family (universal by eps, patches by area,
corruptions by severity), the sanity checks and the gradient-masking diagnostics, as
``robustseg bench`` prints them; ``--model/--defense/--attack``: every table of that part.
Two: the mIoU matrices and the threat-family tables side by side with their difference, and
the failed checks of each.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

if TYPE_CHECKING:
    from robustseg.rundir.results import BenchResults


_Filter = Annotated[
    str | None,
    typer.Option(help="Comma-separated labels: print every table of these only (a part)."),
]


def _names(text: str | None) -> list[str]:
    return [] if text is None else [n.strip() for n in text.split(",") if n.strip()]


def _side_by_side(
    title: str,
    header: list[str],
    rows: list[tuple[str, list[float | None]]],
    theirs: dict[str, list[float | None]],
) -> Table:
    """``left | right (right - left)`` per cell; a row or value the right lacks is ``-``."""
    from robustseg.rundir.labels import format_value

    table = Table(title=escape(title))
    table.add_column("defense", style="bold")
    for name in header:
        table.add_column(escape(name), justify="right")
    for defense, values in rows:
        other = theirs.get(defense, [None] * len(values))
        cells = []
        for value, their in zip(values, other, strict=True):
            diff = "" if value is None or their is None else f" ({their - value:+.3f})"
            cells.append(f"{format_value(value)} | {format_value(their)}{diff}")
        table.add_row(escape(defense), *cells)
    return table


def _compare(results: BenchResults, right: BenchResults, where: str) -> list[Table]:
    """The L-p mIoU matrices, then every threat-family table, of both results."""
    from robustseg.report.headline import matrix_title
    from robustseg.report.threats import family_tables, panel_families
    from robustseg.rundir.labels import eps_label

    tables = []
    for model in results.models:
        for attack in results.attacks:
            rows, eps_list, values = results.matrix(model, attack)
            theirs = {
                d: [
                    None if (c := right.cell(model, d, attack, e)) is None else c.miou
                    for e in eps_list
                ]
                for d in rows
            }
            title = f"{matrix_title(results, model, attack)}  {where}"
            header = [eps_label(e) for e in eps_list]
            tables.append(
                _side_by_side(title, header, list(zip(rows, values, strict=True)), theirs)
            )
        for family in panel_families(results):
            other = {t.title: t for t in family_tables(right, model, family)}
            for table in family_tables(results, model, family):
                match = other.get(table.title)
                theirs = {} if match is None or match.header != table.header else dict(match.rows)
                tables.append(
                    _side_by_side(f"{table.title}  {where}", table.header, table.rows, theirs)
                )
    return tables


def show(
    directory: Annotated[
        Path, typer.Argument(help="A bench --out directory, or its results.json.")
    ],
    other: Annotated[
        Path | None, typer.Argument(help="A second directory to compare with (side by side).")
    ] = None,
    show_all: Annotated[
        bool,
        typer.Option("--all", help="Every table, also of a large grid (default: its summary)."),
    ] = False,
    model: _Filter = None,
    defense: _Filter = None,
    attack: _Filter = None,
) -> None:
    """Print the matrices of a bench result; with two directories, the difference."""
    from robustseg.report import print_results
    from robustseg.report.masking_panel import warning_messages
    from robustseg.report.selection import select
    from robustseg.rundir.results import BenchResults

    names = {"models": _names(model), "defenses": _names(defense), "attacks": _names(attack)}
    chosen = any(names.values())
    results = BenchResults.load(directory)
    if chosen:
        results = select(results, **names)
    if other is None:
        print_results(results, full=show_all or chosen)
        return
    right = BenchResults.load(other)
    if chosen:
        right = select(right, **names)
    console = Console()
    for table in _compare(results, right, f"{directory} | {other} (diff)"):
        console.print(table)
    for where, res in ((directory, results), (other, right)):
        for message in warning_messages(res):
            console.print(f"[bold red]warning ({escape(str(where))}): {escape(message)}[/bold red]")


def register(app: typer.Typer) -> None:
    """Add the command to the root app."""
    app.command("show")(show)
