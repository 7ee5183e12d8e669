"""The benchmark grid runner: trains, evaluates and writes the results of a bench grid.

Example:
    >>> from robustseg.bench import BenchConfig, run_bench  # doctest: +SKIP
    >>> results = run_bench(BenchConfig(epochs=3))  # doctest: +SKIP
"""

from __future__ import annotations

import importlib
from typing import Any

from robustseg.bench.components import ComponentSpec
from robustseg.bench.config import BenchConfig
from robustseg.bench.config_file import load_config
from robustseg.bench.quick import quick_config

__all__ = [
    "BenchConfig",
    "BenchResults",
    "ComponentSpec",
    "load_config",
    "quick_config",
    "run_bench",
]

_LAZY = {"run_bench": "robustseg.bench.runner", "BenchResults": "robustseg.rundir.results"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'robustseg.bench' has no attribute {name!r}")
