"""Natural corruptions as a threat family; registry ``CORRUPTIONS``.

A corruption is created by name and called on a batch at a severity from 1 to 5::

    corrupt = CORRUPTIONS.create("gaussian_noise")
    out = corrupt(images, 3, seed=0, sample_ids=ids)   # images [B,3,H,W] in [0, 1]

Two families: the 15 common corruptions of the published -C benchmarks (Hendrycks &
Dietterich 2019, Michaelis et al. 2019), computed by the ``imagecorruptions`` package
(:mod:`robustseg.corruptions.common`), and robot-specific ones computed with kornia and
torch, batched on the images' device (:mod:`robustseg.corruptions.robot`, names
``robot:*``). :func:`~robustseg.corruptions.evaluate.evaluate_corruptions` scores a model
per corruption and severity. Plugins register in the entry-point group
``robustseg.corruptions``.

``import robustseg.corruptions`` is cheap: torch, imagecorruptions and kornia load when the
registry is first used.
"""

from __future__ import annotations

import importlib
from typing import Any

from robustseg.registry import CORRUPTIONS

__all__ = ["CORRUPTIONS", "Corruption", "CorruptionResults", "evaluate_corruptions"]

_LAZY = {
    "Corruption": "robustseg.corruptions.base",
    "CorruptionResults": "robustseg.corruptions.evaluate",
    "evaluate_corruptions": "robustseg.corruptions.evaluate",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'robustseg.corruptions' has no attribute {name!r}")
    globals()[name] = value = getattr(importlib.import_module(module), name)
    return value
