"""The bench's threat families and the cells each one adds to a training's row.

Every attack of a bench config belongs to the family its registry entry declares
(:attr:`~robustseg.attacks.Attack.threat_family`, read by
:func:`~robustseg.attacks.traits.threat_family`):

- ``lp``: an attack of an eps ball (the default), evaluated at every ``eps > 0``; its
  ``worst-case`` row is the per-image worst over the L-p attacks;
- ``universal``: a fitted attack (:class:`~robustseg.attacks.fitted.FittedAttack`) with an
  eps ball, fitted on the training split at every ``eps > 0`` and applied to the test split;
- ``patch``: a fitted attack that takes ``area``, fitted and evaluated once per area of
  ``patch_areas``; its ``eps`` is the attack's own (1: a patch replaces pixels);
- ``corruption``: each name of ``corruptions`` at every ``severities`` value;
- ``certified``: with a ``certify`` table, one cell per ``sigma``, certified by
  ``segcertify`` (:mod:`robustseg.bench.certify_settings`); its radii are the columns of
  its results, not cells (one set of samples serves every radius).

A cell is a :class:`PlannedCell`: its family, its attack (a corruption as a
:class:`~robustseg.bench.components.ComponentSpec` of its name) and its column (eps, area or
severity; for ``certified`` the certifier as a spec and ``sigma``). The clean cell is family
``clean``, column 0.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

from robustseg.attacks.creation import create_attack
from robustseg.attacks.traits import threat_family
from robustseg.bench.components import ComponentSpec
from robustseg.bench.config import BenchConfig
from robustseg.errors import ConfigError, UnknownNameError
from robustseg.registry import ATTACKS, CORRUPTIONS

__all__ = [
    "CERTIFIED",
    "CLEAN",
    "COLUMN_NAMES",
    "FAMILIES",
    "PlannedCell",
    "attack_family",
    "attacks_of",
    "check_threats",
    "create_threat",
    "plan_cells",
]

#: The threat families, in report order.
FAMILIES = ("lp", "universal", "patch", "corruption")
#: The family of the clean cell.
CLEAN = "clean"
#: The family of certified cells (a lower bound, not an attack: not in :data:`FAMILIES`).
CERTIFIED = "certified"
#: What the column of a family's cells holds.
COLUMN_NAMES = {
    "clean": "eps",
    "lp": "eps",
    "universal": "eps",
    "patch": "area",
    "corruption": "severity",
    "certified": "sigma",
}
#: ``eps`` of a corruption cell: no eps ball.
CORRUPTION_EPS = 0.0
#: Arguments of a patch attack that ``patch_areas`` sets.
_AREA_ARGS = ("area", "patch_size")


@functools.lru_cache(maxsize=128)
def attack_family(name: str) -> str:
    """The family of the ATTACKS entry ``name``: ``patch``, ``universal`` or ``lp``
    (:func:`~robustseg.attacks.traits.threat_family`, cached per name).

    Raises:
        ConfigError: the entry declares another family.
        UnknownNameError: an unknown attack name.
    """
    return threat_family(name)


def attacks_of(config: BenchConfig, family: str) -> tuple[ComponentSpec, ...]:
    """The attacks of ``config`` in ``family``, in config order."""
    return tuple(a for a in config.attacks if attack_family(a.name) == family)


@dataclass(frozen=True)
class PlannedCell:
    """One cell of a training's row.

    Attributes:
        family: ``clean``, ``lp``, ``universal``, ``patch``, ``corruption`` or ``certified``.
        attack: the attack (for a corruption: a spec of its name; for ``certified``: the
            certifier's, without ``sigma``); ``None`` when clean.
        column: eps (``clean``, ``lp``, ``universal``), area (``patch``), severity
            (``corruption``) or sigma (``certified``).
    """

    family: str
    attack: ComponentSpec | None
    column: float

    @property
    def eps(self) -> float:
        """The cell's eps: the column, 1 for a patch (its own), 0 for a corruption or a
        certified cell (no eps ball: its radii are its results' columns)."""
        if self.family == "patch" and self.attack is not None:
            fixed = getattr(ATTACKS.get(self.attack.name), "fixed_parameters", {})
            return float(fixed.get("eps", 1.0))
        if self.family in ("corruption", CERTIFIED):
            return CORRUPTION_EPS
        return float(self.column)

    @property
    def label(self) -> str:
        """``clean`` or the attack's display name."""
        return CLEAN if self.attack is None else self.attack.display

    def describe(self) -> str:
        """``clean``, ``pgd eps=0.01``, ``patch area=0.05``, ``fog severity=3``."""
        if self.attack is None:
            return CLEAN
        return f"{self.label} {COLUMN_NAMES[self.family]}={self.column:g}"


def plan_cells(config: BenchConfig) -> list[PlannedCell]:
    """The cells of one training: clean, then each family's (attack, column) in order, the
    certified cells (one per sigma) last."""
    cells = [PlannedCell(CLEAN, None, 0.0)]
    for family in ("lp", "universal"):
        cells += [
            PlannedCell(family, a, e)
            for a in attacks_of(config, family)
            for e in config.eps
            if e > 0
        ]
    cells += [
        PlannedCell("patch", a, s) for a in attacks_of(config, "patch") for s in config.patch_areas
    ]
    cells += [
        PlannedCell("corruption", ComponentSpec(name), float(s))
        for name in config.corruptions
        for s in config.severities
    ]
    if config.certify is not None:
        from robustseg.bench.certify_settings import CERTIFIER, segcertify_args

        spec = ComponentSpec(CERTIFIER, segcertify_args(config.certify))
        cells += [PlannedCell(CERTIFIED, spec, float(s)) for s in config.certify["sigma"]]
    return cells


def check_threats(config: BenchConfig) -> None:
    """The checks across keys: a patch attack needs ``patch_areas`` and may not set its size;
    every name of ``corruptions`` is a CORRUPTIONS entry.

    Raises:
        ConfigError: naming the key and the attack.
        UnknownNameError: an unknown corruption, with the closest names.
    """
    for name in config.corruptions:
        try:
            CORRUPTIONS.get(name)
        except UnknownNameError as exc:
            raise UnknownNameError(f"`corruptions`: {exc.message}", hint=exc.hint) from None
    for spec in attacks_of(config, "patch"):
        given = [k for k in _AREA_ARGS if k in spec.args]
        if given:
            raise ConfigError(
                f"Expected no `{given[0]}` in the args of the patch attack '{spec.display}', "
                f"but got {given[0]}={spec.args[given[0]]!r}",
                hint="the bench evaluates a patch at every area of `patch_areas`, e.g. "
                f"patch_areas = [{spec.args[given[0]] if given[0] == 'area' else 0.05}]",
            )
        if not config.patch_areas:
            raise ConfigError(
                f"Expected `patch_areas` to list at least one area for the patch attack "
                f"'{spec.display}', but got []",
                hint="e.g. patch_areas = [0.02, 0.05, 0.1] (fractions of the image)",
            )


def create_threat(cell: PlannedCell, seed: int, data: Any | None = None) -> Any:
    """The attack (or corrupted-images callable, or certifier) of a cell, seeded; ``None``
    when clean.

    A certified cell's certifier is created with ``sigma`` = the column. A fitted attack
    comes unfitted; a patch is created with ``area`` = the column, the others with ``eps``
    = the column, which wins over their args. ``data`` (the test split)
    gives its ``ignore_index`` and ``free_class``
    (:func:`~robustseg.attacks.creation.create_attack`).
    """
    spec = cell.attack
    if spec is None:
        return None
    if cell.family == CERTIFIED:
        from robustseg.registry import CERTIFIERS

        return CERTIFIERS.create(spec.name, sigma=cell.column, **spec.args)
    if cell.family == "corruption":
        from robustseg.corruptions.evaluate import CorruptedImages

        return CorruptedImages(
            CORRUPTIONS.create(spec.name), int(cell.column), seed, name=spec.name
        )
    if cell.family == "patch":
        return create_attack(spec, data=data, seed=seed, area=cell.column)
    return create_attack(spec, eps=cell.column, data=data, seed=seed)
