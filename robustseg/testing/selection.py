"""Which registry entries the contract tests run on: all of them, or those of the sources
``--robustseg-contracts`` names."""

from __future__ import annotations

from collections.abc import Iterable

from robustseg.registry import BUILTIN_SOURCE, REGISTRIES, RegistryEntry

__all__ = ["KINDS", "contract_names", "entry_sources", "select_sources", "selected_sources"]

#: The kinds with a contract, by their ``REGISTRIES`` key.
KINDS = ("attacks", "attack_losses", "defenses", "distances", "datasets", "models", "certifiers")

_selected: set[str] | None = None


def select_sources(sources: Iterable[str] | None) -> None:
    """Restrict the contract tests to the entries of ``sources`` (``None``: every entry).

    Args:
        sources: distribution names (``robustseg-trades``), top-level module names of
            entries (``robustseg_trades``) or ``robustseg`` for the built-ins.
    """
    global _selected
    _selected = None if sources is None else {s.strip() for s in sources if s.strip()}


def selected_sources() -> set[str] | None:
    """The sources selected by :func:`select_sources` (``None``: every entry)."""
    return None if _selected is None else set(_selected)


def entry_sources(entry: RegistryEntry) -> set[str]:
    """The names that select ``entry``: its distribution (as given and with ``_`` for
    ``-``) and the top-level package of the module that defines it."""
    module = (getattr(entry.obj, "__module__", "") or "").split(".")[0]
    names = {entry.source, entry.source.replace("-", "_"), module}
    if entry.source == BUILTIN_SOURCE:
        names.add(BUILTIN_SOURCE)
    return {n for n in names if n}


def contract_names(kind: str) -> list[str]:
    """The names of ``kind`` (a ``REGISTRIES`` key) the contract tests run on.

    Args:
        kind: e.g. ``"attacks"``.

    Returns:
        Every registered name, or with :func:`select_sources` only those of the selected
        sources, in the registry's natural order.

    Raises:
        KeyError: an unknown kind.
    """
    registry = REGISTRIES[kind]
    if _selected is None:
        return registry.list()
    return [e.name for e in registry.entries() if entry_sources(e) & _selected]
