"""Entry-point plugins: discovery, the switches that turn them off, loading in isolation.

A registry of kind ``attacks`` reads the entry points of group ``robustseg.attacks`` at its
first use and loads each one only when it is needed. A plugin that fails to import is
recorded as ``broken`` with its error and traceback (:class:`PluginStatus`) and never
breaks listing, the other plugins or the CLI, as in stevedore.
``ROBUSTSEG_NO_PLUGINS=1`` records every entry point as ``disabled`` (never imported);
``ROBUSTSEG_DISABLE_PLUGINS=trades,robustseg.attacks:foo`` disables single ones.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import traceback
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from robustseg.registry.entries import PluginStatus

if TYPE_CHECKING:
    from importlib import metadata

__all__ = [
    "DISABLE_PLUGINS_ENV",
    "NO_PLUGINS_ENV",
    "disabled_entry_points",
    "load_entry_point",
    "plugins_disabled",
    "read_entry_points",
]

logger = logging.getLogger("robustseg.registry")

NO_PLUGINS_ENV = "ROBUSTSEG_NO_PLUGINS"
DISABLE_PLUGINS_ENV = "ROBUSTSEG_DISABLE_PLUGINS"


def plugins_disabled() -> bool:
    """Whether plugin autoload is turned off by ``ROBUSTSEG_NO_PLUGINS``."""
    return os.environ.get(NO_PLUGINS_ENV, "").strip().lower() not in ("", "0", "false", "no")


def disabled_entry_points() -> set[str]:
    """The entry points ``ROBUSTSEG_DISABLE_PLUGINS`` names (``name`` or ``group:name``)."""
    raw = os.environ.get(DISABLE_PLUGINS_ENV, "")
    return {item.strip() for item in raw.split(",") if item.strip()}


def _status(group: str, ep: metadata.EntryPoint) -> PluginStatus:
    dist = getattr(ep, "dist", None)
    return PluginStatus(
        group=group,
        name=ep.name,
        value=ep.value,
        distribution=dist.name if dist is not None else "?",
        version=dist.version if dist is not None else "?",
        status="pending",
    )


def read_entry_points(
    group: str,
) -> tuple[dict[str, PluginStatus], dict[str, metadata.EntryPoint]]:
    """Discover the entry points of ``group`` without importing any of them.

    With autoload off every entry point is recorded as disabled (never imported), so
    ``robustseg plugins`` still shows what is installed and would otherwise run. Of two
    distributions declaring one name the first is kept and the second reported broken.

    Args:
        group: the entry-point group, e.g. ``robustseg.defenses``.

    Returns:
        ``(statuses, pending)``: the status of every entry point by name (a duplicate as
        ``name@distribution``), and the entry points still to load by name.
    """
    all_off = plugins_disabled()
    disabled = disabled_entry_points()
    statuses: dict[str, PluginStatus] = {}
    pending: dict[str, metadata.EntryPoint] = {}
    from importlib import metadata  # at first use: its import is a third of the CLI's start-up

    for ep in metadata.entry_points(group=group):
        status = _status(group, ep)
        if all_off or ep.name in disabled or f"{group}:{ep.name}" in disabled:
            statuses[ep.name] = dataclasses.replace(status, status="disabled")
            continue
        if ep.name in statuses:
            first = statuses[ep.name]
            statuses[f"{ep.name}@{status.distribution}"] = dataclasses.replace(
                status,
                status="broken",
                error=f"DuplicateNameError: '{ep.name}' is also declared by {first.distribution}",
            )
            continue
        statuses[ep.name] = status
        pending[ep.name] = ep
    return statuses, pending


def load_entry_point(
    ep: metadata.EntryPoint, status: PluginStatus, add: Callable[[Any], None]
) -> PluginStatus:
    """Import one entry point and hand its object to ``add``, isolating any failure.

    Args:
        ep: the entry point.
        status: its status so far (``pending``).
        add: registers the loaded object (it may raise, e.g. on a duplicate name).

    Returns:
        The new status: ``loaded``, or ``broken`` with the error and traceback (also
        logged as a warning).
    """
    try:
        add(ep.load())
    except Exception as exc:  # a broken plugin must never break the registry
        logger.warning(
            "robustseg plugin %s:%s from %s %s is broken and was skipped: %s: %s",
            status.group,
            status.name,
            status.distribution,
            status.version,
            type(exc).__name__,
            exc,
        )
        return dataclasses.replace(
            status,
            status="broken",
            error=f"{type(exc).__name__}: {exc}",
            traceback=traceback.format_exc(),
        )
    return dataclasses.replace(status, status="loaded")
