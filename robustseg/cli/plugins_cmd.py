"""``robustseg plugins``: every discovered entry point and whether it loaded."""

from __future__ import annotations

import os
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from robustseg.registry import DISABLE_PLUGINS_ENV, REGISTRIES, plugins_disabled

_STYLE = {"loaded": "green", "broken": "red", "disabled": "yellow", "pending": "dim"}


def show_plugins(
    traceback: Annotated[
        bool, typer.Option("--traceback", help="Show the full traceback of broken plugins.")
    ] = False,
) -> None:
    """Show each plugin entry point: group, name, distribution, version, status, error.

    Status ``loaded`` runs; ``disabled`` (``ROBUSTSEG_NO_PLUGINS``, ``ROBUSTSEG_DISABLE_PLUGINS``)
    and ``broken`` never run. Plugins come only from installed entry points (groups
    ``robustseg.*``); disabled ones are never imported.
    """
    console = Console()
    if plugins_disabled():
        console.print(
            "Plugin autoload is off (ROBUSTSEG_NO_PLUGINS is set): none of these is imported."
        )
    elif os.environ.get(DISABLE_PLUGINS_ENV, "").strip():
        console.print(f"Disabled by {DISABLE_PLUGINS_ENV}: {os.environ[DISABLE_PLUGINS_ENV]}")
    table = Table(show_edge=False)
    for column in ("group", "name", "distribution", "version", "status", "error"):
        table.add_column(column)
    found = [plugin for registry in REGISTRIES.values() for plugin in registry.plugins()]
    for plugin in found:
        style = _STYLE[plugin.status]
        table.add_row(
            plugin.group,
            plugin.name,
            plugin.distribution,
            plugin.version,
            f"[{style}]{plugin.status}[/{style}]",
            plugin.error,
        )
    if not found:
        console.print("No plugins installed (entry-point groups robustseg.*).")
        return
    if console.is_terminal:
        console.print(table)
    else:
        # Piped or captured: whole values, one plugin per line, nothing truncated to a width.
        for plugin in found:
            fields = [plugin.group, plugin.name, plugin.distribution, plugin.version, plugin.status]
            typer.echo("\t".join([*fields, plugin.error]).rstrip())
    if traceback:
        for plugin in found:
            if plugin.traceback:
                console.print(f"\n[bold]{plugin.group}:{plugin.name}[/bold]\n{plugin.traceback}")


def register(app: typer.Typer) -> None:
    """Add the command to the root app."""
    app.command("plugins")(show_plugins)
