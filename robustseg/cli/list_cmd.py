"""``robustseg list [KIND] [PATTERN]``: the registered components with descriptions."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from robustseg.errors import ConfigError
from robustseg.registry import REGISTRIES


def list_components(
    kind: Annotated[
        str | None,
        typer.Argument(help=f"One of: {', '.join(REGISTRIES)}. All kinds when left out."),
    ] = None,
    pattern: Annotated[str, typer.Argument(help="fnmatch pattern, e.g. '*pgd'.")] = "*",
) -> None:
    """List the models, datasets, attacks, losses, defenses, distances, corruptions, certifiers."""
    if kind is not None and kind not in REGISTRIES:
        # "attack", "attack loss" and "losses" name their kinds too.
        aliases = {reg.singular: k for k, reg in REGISTRIES.items()}
        aliases.update({k.rsplit("_", 1)[-1]: k for k in REGISTRIES})
        if kind in aliases:
            kind = aliases[kind]
        else:
            raise ConfigError(
                f"Unknown kind '{kind}'", hint=f"choose one of: {', '.join(REGISTRIES)}"
            )
    kinds = [kind] if kind else list(REGISTRIES)
    console = Console()
    for name in kinds:
        registry = REGISTRIES[name]
        table = Table(title=name, title_justify="left", show_edge=False)
        table.add_column("name", style="bold")
        table.add_column("description")
        table.add_column("from")
        for entry in registry.entries(pattern):
            table.add_row(entry.name, entry.description, entry.source)
        console.print(table)
        broken = [p for p in registry.plugins() if p.status == "broken"]
        for plugin in broken:
            console.print(
                f"[red]broken plugin[/red] {plugin.group}:{plugin.name} from "
                f"{plugin.distribution} {plugin.version}: {plugin.error}"
            )


def register(app: typer.Typer) -> None:
    """Add the command to the root app."""
    app.command("list")(list_components)
