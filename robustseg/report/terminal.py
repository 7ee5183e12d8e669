"""The bench matrices printed to the terminal (``robustseg bench`` and ``robustseg show``)."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

from robustseg.bench.results import BenchResults, eps_label, format_value
from robustseg.report.best import marked_matrix

__all__ = ["print_matrices"]

_LEVEL_STYLES = {"warning": "yellow", "ok": "green"}


def print_matrices(results: BenchResults, console: Console | None = None) -> None:
    """Print each mIoU matrix (the best of a column in green) and the sanity checks.

    Args:
        results: the bench results.
        console: where to print (a new :class:`rich.console.Console` by default).
    """
    console = console or Console()
    for model in results.models:
        for attack in results.attacks:
            table = Table(title=f"{model} / {attack}: mIoU", title_justify="left")
            table.add_column("defense", style="bold")
            for eps in results.eps:
                table.add_column(eps_label(eps), justify="right")
            for defense, cells in marked_matrix(results, model, attack):
                texts = [
                    f"[green]{format_value(v)}[/green]" if best else format_value(v)
                    for v, best in cells
                ]
                table.add_row(defense, *texts)
            console.print(table)
    if not results.complete:
        console.print(f"[yellow]Partial result: {len(results.missing)} cells missing.[/yellow]")
    for finding in results.sanity:
        style = _LEVEL_STYLES.get(finding.level, "")
        console.print(
            f"[{style}]{finding.level}[/{style}]: {finding.message}" if style else finding.message
        )
