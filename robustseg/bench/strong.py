"""The strong evaluation (``strong = true``, ``--strong``): the attacks it adds to a grid.

With ``strong`` on, every training is also attacked with the entries of ``ATTACKS`` that
declare they join it (:attr:`~robustseg.attacks.Attack.strong_min_classes`, read by
:func:`~robustseg.attacks.traits.strong_entries`): ``sea`` (the SEA ensemble of APGD runs
with segmentation losses, ``strong_steps`` iterations per run when set: it
:attr:`~robustseg.attacks.Attack.takes_strong_steps`) and, when adv-lib is installed and
the test split has at least as many classes as an entry needs, the ``advlib:*`` entries
that support that many classes. They join ``attacks`` after the listed ones, so they are
cells like any other (cached under their ``describe()``), they are in results.json's
config, and the ``worst-case`` row covers them. An attack the config already lists (by
name, or a label it already uses) is not added twice.
"""

from __future__ import annotations

import dataclasses

from robustseg.attacks.traits import declared, strong_entries
from robustseg.bench.components import ComponentSpec
from robustseg.bench.config import BenchConfig

__all__ = ["strong_attacks", "with_strong"]


def _strong_spec(name: str, strong_steps: int | None) -> ComponentSpec:
    """``name`` as strong adds it: ``strong_steps`` set where it takes them."""
    argument = declared(name, "iteration_argument")
    if strong_steps is None or argument is None or not declared(name, "takes_strong_steps"):
        return ComponentSpec(name)
    return ComponentSpec(name, {argument: strong_steps})


def strong_attacks(config: BenchConfig, num_classes: int) -> tuple[ComponentSpec, ...]:
    """The attacks ``strong`` adds to ``config.attacks`` (none when ``strong`` is off).

    Args:
        config: the bench config as given.
        num_classes: the test split's number of classes.

    Returns:
        The entries :func:`~robustseg.attacks.traits.strong_entries` gives (``sea`` with
        ``strong_steps``, the usable ``advlib:*`` entries), less those the config already
        lists.
    """
    if not config.strong:
        return ()
    taken = {a.name for a in config.attacks} | {a.display for a in config.attacks}
    candidates = [_strong_spec(name, config.strong_steps) for name in strong_entries(num_classes)]
    return tuple(spec for spec in candidates if spec.name not in taken)


def with_strong(config: BenchConfig, num_classes: int) -> BenchConfig:
    """``config`` with :func:`strong_attacks` appended to its attacks (itself when none).

    Appending is idempotent: the result, strong again, adds nothing more.
    """
    added = strong_attacks(config, num_classes)
    if not added:
        return config
    return dataclasses.replace(config, attacks=(*config.attacks, *added))
