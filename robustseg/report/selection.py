"""A part of a bench result: the models, defenses and attacks a user names (``robustseg show
--model/--defense/--attack``), as results the report prints like any other.

The part keeps every cell of the named rows unchanged (the summary rows, ``worst-case``,
``mean-corruption``..., are the grid's own: computed over every attack of the run), so a
table of the part shows the same values as that table of the whole result.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, field

from robustseg.rundir.records import CORRUPTION_WORST, MEAN_CORRUPTION, PATCH_WORST, WORST_CASE
from robustseg.rundir.results import BenchResults
from robustseg.validation import unknown_choice

__all__ = ["SelectedResults", "attack_labels", "select"]

#: The rows a bench computes from its other rows (the part keeps them when named).
_SUMMARY_ROWS = (WORST_CASE, PATCH_WORST, CORRUPTION_WORST, MEAN_CORRUPTION)


@dataclass
class SelectedResults(BenchResults):
    """Results restricted to some rows; ``lp_rows`` are its L-p attack rows, in grid order
    (``worst-case`` among them only when it was named or no attack was)."""

    lp_rows: list[str] = field(default_factory=list)

    @property
    def attacks(self) -> list[str]:
        """The selected L-p attack rows (``worst-case`` included when selected)."""
        return list(self.lp_rows)


def attack_labels(results: BenchResults) -> list[str]:
    """Every attack row a result can be restricted to: its L-p rows, the rows of its other
    families (patch, universal, corruption names) and their summary rows."""
    return [a for family in results.families for a in results.family_attacks(family)]


def _check(what: str, names: Sequence[str], choices: Sequence[str]) -> None:
    for name in names:
        if name not in choices:
            raise unknown_choice(f"{what} (--{what})", name, list(choices))


def select(
    results: BenchResults,
    *,
    models: Sequence[str] = (),
    defenses: Sequence[str] = (),
    attacks: Sequence[str] = (),
) -> SelectedResults:
    """The part of ``results`` of the named models, defenses and attacks (an empty list keeps
    every one); the cells are the same objects, the config and threats are narrowed.

    Args:
        results: the whole bench result.
        models: model labels.
        defenses: defense labels.
        attacks: attack rows of any family (see :func:`attack_labels`), e.g. ``pgd``,
            ``worst-case``, ``fog``, ``mean-corruption``.

    Raises:
        UnknownNameError: a label the grid does not have, with the closest ones.
    """
    _check("model", models, results.models)
    _check("defense", defenses, results.defenses)
    _check("attack", attacks, attack_labels(results))
    keep_models = set(models or results.models)
    keep_defenses = set(defenses or results.defenses)
    keep_attacks = set(attacks or attack_labels(results))
    config = copy.deepcopy(results.config)
    config["models"] = [m for m in config["models"] if m["label"] in keep_models]
    config["defenses"] = [d for d in config["defenses"] if d["label"] in keep_defenses]
    threats = {f: [a for a in names if a in keep_attacks] for f, names in results.threats.items()}
    part = SelectedResults(
        **{name: getattr(results, name) for name in _COPIED},
        config=config,
        threats={f: names for f, names in threats.items() if names},
        lp_rows=[a for a in results.attacks if a in keep_attacks],
    )
    part.cells = [
        c
        for c in results.cells
        if c.model in keep_models
        and c.defense in keep_defenses
        and (c.attack in keep_attacks or (c.kind == "clean" and c.attack not in _SUMMARY_ROWS))
    ]
    part.certified = [
        c for c in results.certified if c.model in keep_models and c.defense in keep_defenses
    ]
    part.trainings = [
        t for t in results.trainings if t.model in keep_models and t.defense in keep_defenses
    ]
    part.diagnostics = [
        d
        for d in results.diagnostics
        if d.get("model") in keep_models and d.get("defense") in keep_defenses
    ]
    part.missing = [k for k in results.missing if _kept(k, keep_models, keep_defenses)]
    return part


def _kept(key: str, models: set[str], defenses: set[str]) -> bool:
    """Whether a ``model/defense/attack/column`` key is of the kept models and defenses."""
    parts = key.split("/")
    return len(parts) < 2 or (parts[0] in models and parts[1] in defenses)


#: The fields a part shares with the whole result.
_COPIED = ("config_hash", "versions", "machine", "computed_on", "seconds", "sanity")
