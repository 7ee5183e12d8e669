"""What a registry holds: :class:`RegistryEntry` per component, :class:`PluginStatus` per
discovered entry point."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["BUILTIN_SOURCE", "PluginStatus", "RegistryEntry"]

#: The ``source`` of the components robustseg itself registers.
BUILTIN_SOURCE = "robustseg"


@dataclass(frozen=True)
class RegistryEntry:
    """One registered component.

    Attributes:
        name: the name it is created by.
        obj: the class or factory function.
        description: one sentence describing it (see
            :func:`robustseg.registry.descriptions.description_of`).
        source: ``"robustseg"`` for built-ins, otherwise the distribution that provides it.
        version: the version of that distribution, when known.
    """

    name: str
    obj: Callable[..., Any]
    description: str
    source: str = BUILTIN_SOURCE
    version: str | None = None


@dataclass(frozen=True)
class PluginStatus:
    """What became of one discovered entry point.

    Attributes:
        group: the entry-point group, e.g. ``robustseg.defenses``.
        name: the entry point's name (the name the component is registered under).
        value: the ``module:attribute`` it points to.
        distribution: the installed distribution that declares it.
        version: that distribution's version.
        status: ``"loaded"``, ``"broken"``, ``"pending"`` (not loaded yet) or ``"disabled"``.
        error: for broken ones, ``ExceptionType: message``.
        traceback: for broken ones, the full traceback.
    """

    group: str
    name: str
    value: str
    distribution: str
    version: str
    status: Literal["loaded", "broken", "pending", "disabled"]
    error: str = ""
    traceback: str = ""
