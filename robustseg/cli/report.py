"""``robustseg report DIR``: write the report of a bench run again, from its directory."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def report(
    directory: Annotated[
        Path,
        typer.Argument(help="A bench --out directory (finished or partial), or its results.json."),
    ],
    gallery: Annotated[
        int | None,
        typer.Option(
            min=0, help="At most N gallery images per defense (0: no gallery; default: all cached)."
        ),
    ] = None,
) -> None:
    """Write DIR/report.html, matrix.md, matrix.csv, heatmap.png and curves.png again.

    The page inlines its styles, charts and images, needs no network and no JavaScript, and
    can be moved, mailed or printed. A partial run's report lists what is missing. Nothing
    is recomputed: the gallery is the one cached with the cells.
    """
    from robustseg.report import rebuild_report

    written = rebuild_report(directory, gallery_size=gallery)
    page = next(p for p in written if p.name == "report.html")
    others = ", ".join(p.name for p in written if p != page)
    typer.echo(f"Wrote {page} (and {others})")


def register(app: typer.Typer) -> None:
    """Add the command to the root app."""
    app.command("report")(report)
