"""The library's registries, one per kind of component, and :data:`REGISTRIES` of them all."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from robustseg.registry.core import Registry

__all__ = [
    "ATTACKS",
    "CERTIFIERS",
    "CORRUPTIONS",
    "DATASETS",
    "DEFENSES",
    "DISTANCES",
    "LOSSES",
    "MODELS",
    "REGISTRIES",
]

MODELS: Registry[Callable[..., Any]] = Registry(
    "models", singular="model", builtins=("robustseg.models",), record_spec=True
)
DATASETS: Registry[Callable[..., Any]] = Registry(
    "datasets", singular="dataset", builtins=("robustseg.datasets",)
)
ATTACKS: Registry[Callable[..., Any]] = Registry(
    "attacks", singular="attack", builtins=("robustseg.attacks",)
)
#: Attack losses (:mod:`robustseg.attacks.losses`): functions, used by name (``loss="ce"``).
LOSSES: Registry[Callable[..., Any]] = Registry(
    "attack_losses", singular="attack loss", builtins=("robustseg.attacks.losses",)
)
DEFENSES: Registry[Callable[..., Any]] = Registry(
    "defenses", singular="defense", builtins=("robustseg.defenses",)
)
DISTANCES: Registry[Callable[..., Any]] = Registry(
    "distances", singular="distance", builtins=("robustseg.defenses.distances",)
)
CORRUPTIONS: Registry[Callable[..., Any]] = Registry(
    "corruptions",
    singular="corruption",
    builtins=("robustseg.corruptions.common", "robustseg.corruptions.robot"),
)
#: Certifiers (:mod:`robustseg.certify`): per-pixel certificates of a model's prediction.
CERTIFIERS: Registry[Callable[..., Any]] = Registry(
    "certifiers", singular="certifier", builtins=("robustseg.certify.segcertify",)
)

#: Every registry by its kind name, as used by ``robustseg list KIND`` and listed by
#: ``robustseg plugins``.
REGISTRIES: dict[str, Registry[Callable[..., Any]]] = {
    reg.kind: reg
    for reg in (MODELS, DATASETS, ATTACKS, LOSSES, DEFENSES, DISTANCES, CORRUPTIONS, CERTIFIERS)
}
