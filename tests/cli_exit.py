"""Running the ``robustseg`` CLI in-process from a test and getting its exit status."""

from __future__ import annotations


def cli_exit_code(argv: list[str]) -> int:
    """The CLI's exit status for ``argv`` (``main`` returns on success and exits otherwise)."""
    from robustseg.cli.app import main

    try:
        main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0
