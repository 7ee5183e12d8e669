"""robustseg: measure and improve the adversarial robustness of segmentation models.

The registries are the entry into everything::

    >>> import robustseg
    >>> model = robustseg.MODELS.create("segformer", variant="tiny", num_classes=2)
    >>> attack = robustseg.ATTACKS.create("pgd", eps=0.01, steps=5)

``import robustseg`` is cheap: torch, transformers and smp load when a registry is first
used or a class is first accessed.
"""

from __future__ import annotations

from typing import Any

from robustseg._version import __version__
from robustseg.errors import (
    AttackError,
    CheckpointError,
    ConfigError,
    DataError,
    DuplicateNameError,
    ExportError,
    MissingDependencyError,
    NumericalError,
    PluginError,
    RobustSegError,
    UnknownNameError,
)
from robustseg.registry import (
    ATTACKS,
    CERTIFIERS,
    CORRUPTIONS,
    DATASETS,
    DEFENSES,
    DISTANCES,
    LOSSES,
    MODELS,
    REGISTRIES,
    Registry,
)

# Public names importable from the top level without importing torch up front.
_LAZY = {
    "SegModel": "robustseg.models.base",
    "SegDataset": "robustseg.datasets.base",
}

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
    "Registry",
]
__all__ += [
    "AttackError",
    "CheckpointError",
    "ConfigError",
    "DataError",
    "DuplicateNameError",
    "ExportError",
    "MissingDependencyError",
    "NumericalError",
    "PluginError",
    "RobustSegError",
    "UnknownNameError",
    "__version__",
    *_LAZY,
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'robustseg' has no attribute {name!r}")
