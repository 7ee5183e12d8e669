"""The strong evaluation (``strong = true``, ``--strong``): the attacks it adds to a grid.

With ``strong`` on, every training is also attacked with ``sea`` (the SEA ensemble of APGD
runs with segmentation losses, ``strong_steps`` iterations per run when set) and, when
adv-lib is installed and the test split has at least as many classes as an entry needs,
the ``advlib:*`` entries that support that many classes. They join ``attacks`` after the
listed ones, so they are cells like any other (cached under their ``describe()``), they
are in results.json's config, and the ``worst-case`` row covers them. An attack the config
already lists (by name, or a label it already uses) is not added twice.
"""

from __future__ import annotations

import dataclasses
import importlib.util

from robustseg.bench.components import ComponentSpec
from robustseg.bench.config import BenchConfig
from robustseg.registry import ATTACKS

__all__ = ["ADVLIB_PREFIX", "STRONG_ATTACK", "advlib_entries", "strong_attacks", "with_strong"]

#: The ensemble every strong evaluation adds.
STRONG_ATTACK = "sea"
#: The prefix of the adv-lib adapter's ATTACKS entries.
ADVLIB_PREFIX = "advlib:"
#: The argument of ``sea`` that ``strong_steps`` sets (iterations of each run).
_SEA_STEPS = "steps"
#: The fewest test classes for which strong adds adv-lib entries.
_ADVLIB_MIN_CLASSES = 3


def advlib_entries(num_classes: int) -> list[str]:
    """The ``advlib:*`` entries a strong evaluation adds on ``num_classes`` classes.

    None when adv-lib is not installed or the data has fewer than 3 classes (on 2 classes
    the minimal-norm attacks were measured to fool nothing, and ALMA prox cannot run);
    else the untargeted entries whose default norm is L-inf (the bench's threat model)
    and that support that many classes (the adapter's ``ENTRIES``).

    Args:
        num_classes: the test split's number of classes.

    Returns:
        The entry names, in the adapter's order.
    """
    if num_classes < _ADVLIB_MIN_CLASSES or importlib.util.find_spec("adv_lib") is None:
        return []
    try:
        from robustseg.attacks.advlib_adapter import ENTRIES
    except ImportError:
        return []
    registered = set(ATTACKS.list())
    return [
        name
        for name, entry in ENTRIES.items()
        if name in registered
        and entry.norms[0] == "linf"
        and not entry.targeted_only
        and entry.min_classes <= num_classes
    ]


def strong_attacks(config: BenchConfig, num_classes: int) -> tuple[ComponentSpec, ...]:
    """The attacks ``strong`` adds to ``config.attacks`` (none when ``strong`` is off).

    Args:
        config: the bench config as given.
        num_classes: the test split's number of classes.

    Returns:
        ``sea`` (with ``strong_steps``) and the usable ``advlib:*`` entries, less those the
        config already lists.
    """
    if not config.strong:
        return ()
    taken = {a.name for a in config.attacks} | {a.display for a in config.attacks}
    sea_args = {} if config.strong_steps is None else {_SEA_STEPS: config.strong_steps}
    candidates = [ComponentSpec(STRONG_ATTACK, sea_args)]
    candidates += [ComponentSpec(name) for name in advlib_entries(num_classes)]
    return tuple(spec for spec in candidates if spec.name not in taken)


def with_strong(config: BenchConfig, num_classes: int) -> BenchConfig:
    """``config`` with :func:`strong_attacks` appended to its attacks (itself when none).

    Appending is idempotent: the result, strong again, adds nothing more.
    """
    added = strong_attacks(config, num_classes)
    if not added:
        return config
    return dataclasses.replace(config, attacks=(*config.attacks, *added))
