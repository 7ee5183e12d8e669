"""The ``--quick`` preset: a real but small bench run of a config."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from robustseg.bench.components import ComponentSpec
from robustseg.bench.config import BenchConfig

__all__ = ["quick_config", "quick_keeps"]

# What ``--quick`` sets: the size of the run (always) ...
_QUICK_SIZE: dict[str, Any] = {
    "image_size": 48,
    "max_train_items": 64,
    "max_test_items": 32,
    "epochs": 2,
}
# ... and what is measured, where the config keeps the defaults.
_QUICK_MEASURE: dict[str, Any] = {
    "attacks": (ComponentSpec("pgd", {"steps": 3}),),
    "eps": (0.0, 0.01, 0.03),
}


def quick_config(base: BenchConfig | None = None) -> BenchConfig:
    """The ``--quick`` preset: a real but small run of ``base`` (default: the default run).

    The size of the run is always the preset's: 48 px, 64 training and 32 test images,
    2 epochs. What is measured is the preset's (PGD with 3 steps at eps 0, 0.01, 0.03) only
    where ``base`` keeps the default ``attacks`` / ``eps``: attacks and eps a config names
    are kept, and still checked (an invalid attack argument is still an error).

    Args:
        base: the config to shrink; ``None`` is the default run, written to
            ``robustseg-runs/quick``.

    Returns:
        The small config.
    """
    config = base or BenchConfig(out=Path("robustseg-runs/quick"))
    kept = quick_keeps(config)
    measure = {k: v for k, v in _QUICK_MEASURE.items() if k not in kept}
    return dataclasses.replace(config, **_QUICK_SIZE, **measure)


def quick_keeps(config: BenchConfig) -> list[str]:
    """The keys ``--quick`` keeps from ``config``: ``attacks``, ``eps`` if not the defaults."""
    defaults = BenchConfig()
    return [k for k in _QUICK_MEASURE if getattr(config, k) != getattr(defaults, k)]
