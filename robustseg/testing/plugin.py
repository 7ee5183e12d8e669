"""The pytest plugin of the contract tests: the option ``--robustseg-contracts``.

Registered through robustseg's ``pytest11`` entry point (or load it with
``pytest -p robustseg.testing.plugin``). With ``--robustseg-contracts=SOURCE[,SOURCE...]``
the contract modules of :mod:`robustseg.testing` join the run, parametrised over the
entries of those sources only (the modules of kinds they provide no entry of are left
out); a source that provides no entry is a usage error naming it. Without the option the
plugin changes nothing.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from robustseg.registry import REGISTRIES
from robustseg.testing.selection import KINDS, contract_names, entry_sources, select_sources

OPTION = "--robustseg-contracts"


def pytest_addoption(parser: pytest.Parser) -> None:
    """Add ``--robustseg-contracts``."""
    group = parser.getgroup("robustseg", "robustseg contract tests")
    group.addoption(
        OPTION,
        action="store",
        default=None,
        metavar="SOURCE[,SOURCE...]",
        help="Run robustseg's contract tests on the entries of these distributions or "
        "modules (e.g. robustseg-trades; 'robustseg' for the built-ins).",
    )


def _provided(source: str) -> bool:
    return any(
        source in entry_sources(entry) for kind in KINDS for entry in REGISTRIES[kind].entries()
    )


def pytest_configure(config: pytest.Config) -> None:
    """Select the sources and add the contract modules of the kinds they provide to the
    files to collect.

    Raises:
        pytest.UsageError: a source that provides no entry of any kind.
    """
    value = config.getoption(OPTION)
    if value is None:
        return
    sources = [s.strip() for s in str(value).split(",") if s.strip()]
    missing = [s for s in sources if not _provided(s)]
    if not sources or missing:
        raise pytest.UsageError(
            f"{OPTION}: no robustseg entry comes from {', '.join(missing) or repr(value)} "
            "(give a distribution or module name as `robustseg plugins` lists it)"
        )
    select_sources(sources)
    here = Path(__file__).parent
    config.args.extend(str(here / f"contract_{k}.py") for k in KINDS if contract_names(k))
