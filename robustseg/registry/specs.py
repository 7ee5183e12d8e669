"""The creation spec a registry records on what it creates (models), so it can be rebuilt."""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

__all__ = ["SPEC_ATTRIBUTE", "keeps_created_spec", "record_spec"]

logger = logging.getLogger(__name__)

T = TypeVar("T", bound=Callable[..., Any])

#: The attribute :meth:`Registry.create` sets on a created model: ``{"name", "args"}``.
SPEC_ATTRIBUTE = "_robustseg_spec"
_KEEPS_SPEC = "_robustseg_keeps_spec"


def keeps_created_spec(factory: T) -> T:
    """Mark a model factory whose result already carries the spec that rebuilds it.

    :meth:`Registry.create` records ``{"name", "args"}`` on what a factory returns. A factory
    that rebuilds a model from what a file records (the ``checkpoint`` entry) returns a model
    whose own spec rebuilds it without that file; marked with this decorator, that spec is
    kept, so the model saved again loads without the original file.
    """
    setattr(factory, _KEEPS_SPEC, True)
    return factory


def record_spec(
    created: Any, factory: Callable[..., Any], name: str, args: Mapping[str, Any]
) -> None:
    """Record ``{"name": name, "args": args}`` on ``created`` as :data:`SPEC_ATTRIBUTE`.

    Kept as it is when ``factory`` is marked with :func:`keeps_created_spec` and ``created``
    already carries a spec; objects without a ``__dict__`` are left without one.
    """
    if getattr(factory, _KEEPS_SPEC, False) and hasattr(created, SPEC_ATTRIBUTE):
        return
    try:
        setattr(created, SPEC_ATTRIBUTE, {"name": name, "args": dict(args)})
    except (AttributeError, TypeError):  # objects without a __dict__ (e.g. slots)
        logger.debug("cannot record the creation spec of '%s'", name)
