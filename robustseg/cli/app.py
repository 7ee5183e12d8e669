"""The root ``robustseg`` typer app: global options, error handling, sub-command wiring.

Each sub-command lives in its own module of this package and exposes ``register(app)``.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys
from typing import Annotated

import typer

from robustseg._version import __version__
from robustseg.errors import RobustSegError

DEBUG_ENV = "ROBUSTSEG_DEBUG"

# Sub-command modules, in the order `robustseg --help` lists them.
_COMMANDS = (
    "robustseg.cli.list_cmd",
    "robustseg.cli.plugins_cmd",
    "robustseg.cli.bench",
    "robustseg.cli.show",
    "robustseg.cli.report",
    "robustseg.cli.train",
    "robustseg.cli.eval",
    "robustseg.cli.attack",
)

app = typer.Typer(
    name="robustseg",
    help="Measure and improve the adversarial robustness of segmentation models.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"robustseg {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_version_callback, is_eager=True, help="Print the version."
        ),
    ] = False,
    debug: Annotated[
        bool,
        typer.Option("--debug", help=f"Show full tracebacks (or set {DEBUG_ENV}=1)."),
    ] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log more.")] = False,
) -> None:
    """robustseg: adversarial robustness of semantic segmentation, free space first."""
    if debug:
        os.environ[DEBUG_ENV] = "1"
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if os.environ.get("WORLD_SIZE", "").strip() not in ("", "1"):
        # Started by torchrun: join the process group before any command runs.
        from robustseg.engine import distributed

        distributed.init()


for _module in _COMMANDS:
    importlib.import_module(_module).register(app)


def debug_enabled() -> bool:
    """Whether tracebacks should be shown (``--debug`` or ``ROBUSTSEG_DEBUG=1``)."""
    return os.environ.get(DEBUG_ENV, "").strip().lower() not in ("", "0", "false", "no")


def main(argv: list[str] | None = None) -> None:
    """Run the CLI; a :class:`RobustSegError` prints one line and a hint and exits 1."""
    try:
        app(args=argv, standalone_mode=True)
    except RobustSegError as exc:
        if debug_enabled():
            raise
        typer.secho(f"Error: {exc.message}", fg=typer.colors.RED, err=True)
        hint = exc.hint or "run again with --debug for the full traceback"
        typer.echo(f"Hint: {hint}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        typer.echo("Interrupted; finished work is kept and a rerun resumes.", err=True)
        sys.exit(130)
