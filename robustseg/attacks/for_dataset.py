"""An attack set up for a dataset: its seed, ignore index and free-space class filled in.

``robustseg eval`` and ``robustseg attack`` build their attacks with :func:`attack_for`, so
an attack argument means the same in both commands.

Example:
    >>> from robustseg import DATASETS
    >>> from robustseg.attacks.for_dataset import attack_for
    >>> data = DATASETS.create("synthetic-indoor", split="test", image_size=32, num_items=2)
    >>> attack = attack_for("pgd", data, eps=0.01, seed=3, steps=2)
    >>> attack.describe()["steps"], attack.describe()["seed"]
    (2, 3)
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any

from robustseg.errors import ConfigError
from robustseg.registry import ATTACKS

__all__ = ["DEDICATED", "attack_for", "check_attack_name", "data_arguments"]

#: Attack arguments :func:`attack_for` takes as its own arguments, never inside ``args``.
DEDICATED = ("eps", "seed", "steps", "target")


def check_attack_name(name: str) -> None:
    """Fail early on an unknown attack, with the reason for torchattacks classes it refuses.

    Raises:
        ConfigError: a torchattacks class that does not work on dense logits (why not).
        UnknownNameError: an unknown name (with the closest names).
    """
    from robustseg.attacks.torchattacks_adapter import UNSUPPORTED, TorchAttack

    if name.startswith("ta:") and name[3:] in UNSUPPORTED:
        TorchAttack(name[3:])  # raises the reason
    ATTACKS.entry(name)


def _accepts(name: str, argument: str) -> bool:
    """Whether the ATTACKS factory ``name`` takes ``argument`` (or any keyword)."""
    try:
        params = inspect.signature(ATTACKS.get(name)).parameters.values()
    except (TypeError, ValueError):
        return True
    return any(p.name == argument or p.kind is inspect.Parameter.VAR_KEYWORD for p in params)


def data_arguments(name: str, dataset: Any, given: Mapping[str, Any]) -> dict[str, Any]:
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
    for key in ("ignore_index", "free_class"):
        value = getattr(dataset, key, None)
        if value is not None and key not in given and _accepts(name, key):
            found[key] = value
    return found


def attack_for(
    name: str,
    dataset: Any,
    *,
    eps: float,
    seed: int = 0,
    steps: int | None = None,
    target: str | None = None,
    args: Mapping[str, Any] | None = None,
) -> Any:
    """Create the ATTACKS entry ``name`` for images of ``dataset``.

    ``seed`` and the dataset's ``ignore_index`` and ``free_class`` are passed when the
    attack takes them (a plugin attack may not; :func:`data_arguments`). An
    attack that fixes its radius (``patch``: its budget is an area) is created without
    ``eps``.

    Args:
        name: the ATTACKS name.
        dataset: the SegDataset attacked (``ignore_index``, ``free_class``).
        eps: the radius in pixel space (unused by an attack that fixes it).
        seed: the seed of the attack's random starts.
        steps: iterations of an iterative attack (``None``: the attack's default).
        target: a targeted goal such as ``"obstacle-to-free"`` (``None``: untargeted).
        args: further attack arguments (not those of :data:`DEDICATED`).

    Returns:
        The attack.

    Raises:
        ConfigError: ``args`` holding a dedicated argument, or an invalid argument.
        UnknownNameError: an unknown attack name.
    """
    kwargs = dict(args or {})
    twice = sorted(set(kwargs) & set(DEDICATED))
    if twice:
        raise ConfigError(
            f"Expected `{twice[0]}` as its own argument of attack_for, not inside `args`"
        )
    if "seed" not in kwargs and _accepts(name, "seed"):
        kwargs["seed"] = seed
    kwargs.update(data_arguments(name, dataset, kwargs))
    if steps is not None:
        kwargs["steps"] = steps
    if target is not None:
        kwargs["target"] = target
    if "eps" in getattr(ATTACKS.get(name), "fixed_parameters", {}):
        return ATTACKS.create(name, **kwargs)
    return ATTACKS.create(name, eps=eps, **kwargs)
