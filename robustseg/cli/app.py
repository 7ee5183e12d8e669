"""The root ``robustseg`` typer app: global options, error handling, sub-command wiring.

Each sub-command lives in its own module of this package and exposes ``register(app)``.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys
from typing import Annotated, NoReturn

import typer

from robustseg._version import __version__
from robustseg.errors import RobustSegError

DEBUG_ENV = "ROBUSTSEG_DEBUG"
#: The exit status of a run stopped with Ctrl-C.
INTERRUPTED = 130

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
    "robustseg.cli.certify",
    "robustseg.cli.export",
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


def _fail(message: str, hint: str) -> NoReturn:
    """One ``Error:`` line and one ``Hint:`` line on stderr, exit status 1."""
    typer.secho(f"Error: {message}", fg=typer.colors.RED, err=True)
    typer.echo(f"Hint: {hint}", err=True)
    sys.exit(1)


def _usage_error(exc: typer.TyperException) -> NoReturn:
    """A command line that does not parse (typer's own errors), as one ``Error:`` line."""
    if type(exc).__name__ == "NoArgsIsHelpError":  # the help is already printed
        sys.exit(2)
    ctx = getattr(exc, "ctx", None)
    path = ctx.command_path if ctx is not None else "robustseg"
    format_message = getattr(exc, "format_message", None)
    message = format_message() if callable(format_message) else str(exc)
    _fail(message, f"see `{path} --help` for the options")


def main(argv: list[str] | None = None) -> None:
    """Run the CLI: bad input prints one ``Error:`` line and a ``Hint:`` line and exits 1.

    Bad input is a :class:`RobustSegError` (a bad value, file or name) or a command line
    that does not parse (an unknown option, a missing value, a value of the wrong type).
    """
    try:
        code = app(args=argv, standalone_mode=False)
    except typer.TyperException as exc:
        _usage_error(exc)
    except typer.Abort:
        typer.echo("Aborted.", err=True)
        sys.exit(1)
    except RobustSegError as exc:
        if debug_enabled():
            raise
        _fail(exc.message, exc.hint or "run again with --debug for the full traceback")
    if code == INTERRUPTED:  # typer turns KeyboardInterrupt into this exit status
        typer.echo("Interrupted; finished work is kept and a rerun resumes.", err=True)
    if isinstance(code, int) and code:
        sys.exit(code)
