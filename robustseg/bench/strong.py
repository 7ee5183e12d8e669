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

from robustseg.attacks.creation import create_attack
from robustseg.attacks.traits import declared, strong_entries
from robustseg.bench.components import ComponentSpec
from robustseg.bench.config import BenchConfig
from robustseg.errors import ConfigError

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

    Raises:
        ConfigError: ``strong_steps`` without ``strong`` (it would be ignored), or a
            ``strong_steps`` that an added attack refuses (named with its own reason).
    """
    if not config.strong:
        if config.strong_steps is not None:
            raise ConfigError(
                f"`strong_steps` = {config.strong_steps} sets the iterations of the strong "
                "evaluation, but `strong` is off, so it would be ignored",
                hint="add --strong (strong = true), or leave out --strong-steps",
            )
        return ()
    taken = {a.name for a in config.attacks} | {a.display for a in config.attacks}
    candidates = [_strong_spec(name, config.strong_steps) for name in strong_entries(num_classes)]
    added = tuple(spec for spec in candidates if spec.name not in taken)
    for spec in added:
        _check_budget(spec, config.strong_steps)
    return added


def _check_budget(spec: ComponentSpec, strong_steps: int | None) -> None:
    """Create ``spec`` once, so that a ``strong_steps`` it refuses is said up front."""
    if strong_steps is None or not spec.args:
        return
    try:
        create_attack(spec)
    except ConfigError as exc:
        raise ConfigError(
            f"Expected `strong_steps` to be a budget every strong attack takes, but "
            f"'{spec.name}' refuses {strong_steps}: {exc.message}",
            hint="raise --strong-steps",
        ) from None


def with_strong(config: BenchConfig, num_classes: int) -> BenchConfig:
    """``config`` with :func:`strong_attacks` appended to its attacks (itself when none).

    Appending is idempotent: the result, strong again, adds nothing more.
    """
    added = strong_attacks(config, num_classes)
    if not added:
        return config
    return dataclasses.replace(config, attacks=(*config.attacks, *added))
