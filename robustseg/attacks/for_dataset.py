"""An attack set up for a dataset from the options of ``robustseg eval`` / ``attack``.

Both commands build their attacks with :func:`attack_for`, a thin call of
:func:`robustseg.attacks.create_attack` (seed, ignore index and free class filled in), so an
attack argument means the same in both commands, in the bench and in defenses.

Example:
    >>> from robustseg import DATASETS
    >>> from robustseg.attacks.for_dataset import attack_for
    >>> data = DATASETS.create("synthetic-indoor", split="test", image_size=32, num_items=2)
    >>> attack = attack_for("pgd", data, eps=0.01, seed=3, steps=2)
    >>> attack.describe()["steps"], attack.describe()["seed"]
    (2, 3)
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from robustseg.attacks.creation import check_attack_name, create_attack
from robustseg.errors import ConfigError

__all__ = ["DEDICATED", "attack_for", "check_attack_name"]

#: Attack arguments :func:`attack_for` takes as its own arguments, never inside ``args``.
DEDICATED = ("eps", "seed", "steps", "target")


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
    """Create the ATTACKS entry ``name`` for images of ``dataset`` from the CLI's options.

    Args:
        name: the ATTACKS name.
        dataset: the SegDataset attacked (``ignore_index``, ``free_class``).
        eps: the radius in pixel space (unused by an attack that fixes it).
        seed: the seed of the attack's random starts (when it takes one).
        steps: iterations of an iterative attack (``None``: the attack's default).
        target: a targeted goal such as ``"obstacle-to-free"`` (``None``: untargeted).
        args: further attack arguments (not those of :data:`DEDICATED`).

    Returns:
        The attack (:func:`~robustseg.attacks.creation.create_attack`).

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
    options = {"steps": steps, "target": target}
    kwargs.update({key: value for key, value in options.items() if value is not None})
    return create_attack({"name": name, **kwargs}, eps=eps, data=dataset, seed=seed)
