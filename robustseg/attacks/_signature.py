"""The public signature of an :class:`~robustseg.attacks.Attack` subclass.

A subclass's ``__init__`` takes its own parameters and ``**common`` for its parent's
(``eps``, ``norm``, ``ignore_index`` ...), which it passes on; a subclass may also fix
some of its parent's parameters (``fixed_parameters``) and have no ``__init__`` at all.
The signature the registry checks arguments against, and that ``inspect`` shows, is
assembled here from both, so every parameter is written once.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from typing import Any

from robustseg.errors import ConfigError

#: The name of the ``**`` parameter that stands for the parent's parameters.
COMMON = "common"


def _own_parameters(cls: type) -> tuple[list[inspect.Parameter], bool]:
    """The parameters ``cls.__init__`` declares itself, and whether it forwards the rest."""
    init = cls.__dict__.get("__init__")
    if init is None or getattr(init, "_fixes_parameters", False):
        return [], True
    own = list(inspect.signature(init).parameters.values())[1:]
    forwards = any(p.kind is p.VAR_KEYWORD and p.name == COMMON for p in own)
    return [p for p in own if not (p.kind is p.VAR_KEYWORD and p.name == COMMON)], forwards


def public_signature(cls: type, parent: type) -> inspect.Signature:
    """``cls``'s own parameters plus, where it forwards them, ``parent``'s unfixed ones."""
    own, forwards = _own_parameters(cls)
    if not forwards:
        return inspect.Signature(own)
    fixed: Mapping[str, Any] = cls.__dict__.get("fixed_parameters", {})
    names = {p.name for p in own} | set(fixed)
    inherited = [p for p in inspect.signature(parent).parameters.values() if p.name not in names]
    if any(p.kind is p.VAR_KEYWORD for p in own):
        inherited = [p for p in inherited if p.kind is not p.VAR_KEYWORD]
    # Stable sort by kind: positional parameters first, ``**kwargs`` last.
    return inspect.Signature(sorted([*inherited, *own], key=lambda p: p.kind))


def fixing_init(cls: type, parent: type) -> Callable[..., None]:
    """An ``__init__`` for ``cls`` that passes ``cls.fixed_parameters`` to ``parent``'s.

    Raises (when called):
        ConfigError: one of the fixed parameters is given.
    """
    fixed = dict(cls.__dict__["fixed_parameters"])
    parent_init: Callable[..., None] = parent.__init__  # type: ignore[misc]
    parent_name = getattr(parent, "name", parent.__name__)

    def __init__(self: Any, **kwargs: Any) -> None:
        given = [key for key in kwargs if key in fixed]
        if given:
            key = given[0]
            raise ConfigError(
                f"Attack '{self.name}' fixes `{key}` = {fixed[key]!r}",
                hint=f"use '{parent_name}' to choose `{key}`",
            )
        parent_init(self, **kwargs, **fixed)

    __init__.__qualname__ = f"{cls.__qualname__}.__init__"
    __init__._fixes_parameters = True  # type: ignore[attr-defined]
    return __init__
