"""One way to create an attack: :func:`create_attack`, from a spec and the data's arguments.

Defenses (their training attack), the bench (every cell, probe and cache key) and the CLI
(``robustseg attack`` / ``eval``) create their attacks here, so an attack argument means
the same everywhere::

    >>> from robustseg import DATASETS
    >>> from robustseg.attacks import create_attack
    >>> data = DATASETS.create("synthetic-indoor", split="test", image_size=32, num_items=1)
    >>> attack = create_attack({"name": "pgd", "steps": 2}, eps=0.02, data=data, seed=3)
    >>> attack.eps, attack.describe()["steps"], attack.seed, attack.free_class
    (0.02, 2, 3, 1)
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any

from robustseg.errors import ConfigError
from robustseg.registry import ATTACKS

__all__ = ["DATA_ARGUMENTS", "check_attack_name", "create_attack", "data_arguments", "spec_parts"]

#: The attack arguments a dataset gives (its attributes of the same names).
DATA_ARGUMENTS = ("ignore_index", "free_class")


def spec_parts(spec: Any) -> tuple[str, dict[str, Any]]:
    """``(name, args)`` of an attack spec: a name, a ``{"name": ..., **args}`` mapping, or an
    object with ``name`` and ``args`` (a :class:`~robustseg.bench.config.ComponentSpec`).

    Raises:
        ConfigError: a mapping without ``"name"``, or something else.
    """
    if isinstance(spec, str):
        return spec, {}
    if isinstance(spec, Mapping):
        if "name" not in spec:
            raise ConfigError(
                f"Expected argument `attack` as a dict to contain 'name', but got keys "
                f"{sorted(spec)}",
                hint='e.g. {"name": "pgd", "eps": 0.01, "steps": 3}',
            )
        args = dict(spec)
        return str(args.pop("name")), args
    name, given = getattr(spec, "name", None), getattr(spec, "args", None)
    if isinstance(name, str) and isinstance(given, Mapping):
        return name, dict(given)
    raise ConfigError(
        f"Expected argument `attack` to be an attack, a name, a dict or a ComponentSpec, "
        f"but got {type(spec).__name__}"
    )


def _accepts(name: str, argument: str) -> bool:
    """Whether the ATTACKS entry ``name`` takes ``argument`` (or any keyword)."""
    try:
        params = inspect.signature(ATTACKS.get(name)).parameters.values()
    except (TypeError, ValueError):
        return True
    return any(p.name == argument or p.kind is inspect.Parameter.VAR_KEYWORD for p in params)


def data_arguments(name: str, data: Any, given: Mapping[str, Any]) -> dict[str, Any]:
    """The dataset's ``ignore_index`` and ``free_class`` for the ATTACKS entry ``name``:
    those it takes and ``given`` does not set (a patch is placed on the free class; a
    named goal aims at it; a label of the ignore index is never attacked).

    Example:
        >>> from robustseg import DATASETS
        >>> data = DATASETS.create("synthetic-indoor", split="test", image_size=32, num_items=1)
        >>> data_arguments("pgd", data, {"ignore_index": 0})
        {'free_class': 1}
    """
    found: dict[str, Any] = {}
    for key in DATA_ARGUMENTS:
        value = getattr(data, key, None)
        if value is not None and key not in given and _accepts(name, key):
            found[key] = value
    return found


def _is_attack_object(spec: Any) -> bool:
    return callable(spec) and hasattr(spec, "describe") and not isinstance(spec, type)


def create_attack(
    spec: Any,
    *,
    eps: float | None = None,
    data: Any | None = None,
    seed: int | None = None,
    **overrides: Any,
) -> Any:
    """Create an attack from ``spec`` with the data's arguments.

    The arguments, from weakest to strongest: ``seed`` (when the attack takes one), the
    dataset's ``ignore_index`` and ``free_class`` (:func:`data_arguments`), the spec's own
    args, ``overrides`` (a bench's ``area``, the CLI's ``steps`` ...) and ``eps``, which an
    attack that fixes its radius (``patch``: its budget is an area) is created without.

    Args:
        spec: an ATTACKS name, a ``{"name": ..., **args}`` mapping, a
            :class:`~robustseg.bench.config.ComponentSpec`-like object (``name``,
            ``args``), or an attack object (anything callable as ``attack(model, images,
            labels)`` with a ``describe()`` method), returned as it is.
        eps: the radius in pixel space (``None``: the spec's or the attack's default).
        data: the dataset attacked (``ignore_index``, ``free_class``), or ``None``.
        seed: the seed of the attack's random numbers, unless the spec sets one.
        **overrides: further arguments, winning over the spec's.

    Returns:
        The attack.

    Raises:
        ConfigError: an invalid spec or argument; arguments given with an attack object.
        UnknownNameError: an unknown attack name (with the closest names).
    """
    if _is_attack_object(spec):
        given = [k for k, v in {"eps": eps, "data": data, "seed": seed}.items() if v is not None]
        if given or overrides:
            raise ConfigError(
                f"Expected no {sorted([*given, *overrides])} with an attack object "
                f"'{getattr(spec, 'name', type(spec).__name__)}': it is used as it is",
                hint="pass the attack's name or spec to create it with these arguments",
            )
        return spec
    name, args = spec_parts(spec)
    kwargs: dict[str, Any] = {}
    if seed is not None and "seed" not in args and _accepts(name, "seed"):
        kwargs["seed"] = seed
    if data is not None:
        kwargs.update(data_arguments(name, data, args))
    kwargs.update(args)
    kwargs.update(overrides)
    if eps is not None and "eps" not in getattr(ATTACKS.get(name), "fixed_parameters", {}):
        kwargs["eps"] = eps
    return ATTACKS.create(name, **kwargs)


def check_attack_name(name: str) -> None:
    """Fail early on an unknown attack, with the reason for torchattacks classes it refuses.

    Raises:
        ConfigError: a torchattacks class that does not work on dense logits (why not).
        UnknownNameError: an unknown name (with the closest names).
    """
    from robustseg.attacks.torchattacks_adapter import check_entry_name

    check_entry_name(name)
    ATTACKS.entry(name)
