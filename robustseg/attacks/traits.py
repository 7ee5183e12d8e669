"""What the bench reads about an attack: the attributes its ATTACKS entry declares.

Every attack declares, as attributes of its class (see :class:`~robustseg.attacks.Attack`,
where each one is documented with its default), what the bench, the report and the CLI
need to treat it right, so that no module outside ``robustseg.attacks`` knows an attack by
its name:

- :attr:`~robustseg.attacks.Attack.threat_family`: ``lp`` (default), ``universal`` or
  ``patch``;
- :attr:`~robustseg.attacks.Attack.iteration_argument` and
  :meth:`~robustseg.attacks.Attack.iterations_per_image`: the argument the diagnostics
  double and the iterations the sanity checks compare;
- :attr:`~robustseg.attacks.Attack.strength_rank`: the diagnostics' reference attack;
- :attr:`~robustseg.attacks.Attack.gradient_free`: what the ``gradient-free`` diagnostic
  runs (:data:`GRADIENT_FREE`);
- :attr:`~robustseg.attacks.Attack.min_classes`,
  :attr:`~robustseg.attacks.Attack.strong_min_classes`,
  :attr:`~robustseg.attacks.Attack.takes_strong_steps` and
  :attr:`~robustseg.attacks.Attack.requires`: what ``strong`` adds.

An entry that is a factory function rather than a class (the ``ta:*`` and ``advlib:*``
adapters') carries the same attributes; an entry without one gets the documented default.

Example:
    >>> threat_family("patch"), iterations_per_image("sea", {"steps": 10})
    ('patch', 30)
"""

from __future__ import annotations

import importlib.util
from collections.abc import Mapping, Sequence
from typing import Any, Protocol, TypeVar

from robustseg.attacks.base import Attack, declared_iterations
from robustseg.attacks.random_search import RandomSearch
from robustseg.errors import ConfigError
from robustseg.registry import ATTACKS

__all__ = [
    "FITTED_FAMILIES",
    "GRADIENT_FREE",
    "THREAT_FAMILIES",
    "declared",
    "is_fitted",
    "iterations_per_image",
    "reference_attack",
    "strong_entries",
    "threat_family",
]

#: The threat families an attack may declare.
THREAT_FAMILIES = ("lp", "universal", "patch")
#: The families whose attack is fitted on the training split before it is applied.
FITTED_FAMILIES = ("universal", "patch")
#: The attack the diagnostics' ``gradient-free`` check runs (with its defaults).
GRADIENT_FREE = RandomSearch.name


class _Named(Protocol):
    @property
    def name(self) -> str: ...


_Spec = TypeVar("_Spec", bound=_Named)


def declared(name: str, attribute: str) -> Any:
    """The ``attribute`` the ATTACKS entry ``name`` declares, or :class:`Attack`'s default.

    Raises:
        UnknownNameError: an unknown attack name.
    """
    return getattr(ATTACKS.get(name), attribute, getattr(Attack, attribute))


def threat_family(name: str) -> str:
    """The threat family of the ATTACKS entry ``name`` (``lp`` unless it declares another).

    Raises:
        ConfigError: a family that is none of :data:`THREAT_FAMILIES`, naming the attack.
        UnknownNameError: an unknown attack name.
    """
    family = declared(name, "threat_family")
    if family not in THREAT_FAMILIES:
        raise ConfigError(
            f"Expected attack '{name}' to declare a threat_family in {list(THREAT_FAMILIES)}, "
            f"but got {family!r}"
        )
    return str(family)


def is_fitted(name: str) -> bool:
    """Whether the ATTACKS entry ``name`` is fitted on training images (``universal``,
    ``patch``) before it is applied."""
    return threat_family(name) in FITTED_FAMILIES


def iterations_per_image(name: str, args: Mapping[str, Any]) -> int | None:
    """The iterations an image costs under ``name`` created with ``args`` (``None``: the
    attack does not say, or is gradient-free); see :meth:`Attack.iterations_per_image`.

    Raises:
        UnknownNameError: an unknown attack name.
    """
    entry = ATTACKS.get(name)
    if isinstance(entry, type) and issubclass(entry, Attack):
        return entry.iterations_per_image(args)
    if getattr(entry, "gradient_free", False):
        return None
    return declared_iterations(entry, args)


def reference_attack(specs: Sequence[_Spec]) -> _Spec | None:
    """The diagnostics' reference attack of ``specs`` (objects with a ``name``): the first
    of the highest :attr:`~Attack.strength_rank` above 0, else the first one."""
    ranked = [(declared(spec.name, "strength_rank"), -i) for i, spec in enumerate(specs)]
    if not ranked:
        return None
    rank, position = max(ranked)
    return specs[-position] if rank > 0 else specs[0]


def strong_entries(num_classes: int) -> list[str]:
    """The ATTACKS entries ``strong`` adds on a test split of ``num_classes`` classes.

    Those declaring :attr:`~Attack.strong_min_classes` at most ``num_classes``, with
    :attr:`~Attack.min_classes` at most that too and the module they
    :attr:`~Attack.requires` installed; strongest (:attr:`~Attack.strength_rank`) first,
    then in registry order.
    """
    found: list[tuple[int, str]] = []
    for entry in ATTACKS.entries():
        least = getattr(entry.obj, "strong_min_classes", None)
        needs = getattr(entry.obj, "min_classes", Attack.min_classes)
        module = getattr(entry.obj, "requires", None)
        if least is None or num_classes < max(least, needs):
            continue
        if module is not None and importlib.util.find_spec(module) is None:
            continue
        found.append((getattr(entry.obj, "strength_rank", 0), entry.name))
    return [name for _, name in sorted(found, key=lambda item: -item[0])]
