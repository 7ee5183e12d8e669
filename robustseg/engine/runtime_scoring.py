"""Scoring on a deployed runtime as well: a model's ``runtime_scorer``, found through wrappers.

A model may carry a ``runtime_scorer`` (the ``onnx`` entry with ``score_with="onnxruntime"``,
:class:`robustseg.models.onnx.entry.RuntimeScorer`): a callable giving the deployed
runtime's logits ``[B, num_classes, H, W]`` of images in [0, 1], and a ``name``.
:func:`~robustseg.engine.evaluate` then scores every image (the adversarial ones crafted on
the model's gradients) with it too.
"""

from __future__ import annotations

from typing import Any

from torch import nn

__all__ = ["runtime_scorer"]

#: Attributes holding the wrapped model: DistributedDataParallel's, a SlidingWindow's.
_WRAPPED = ("module", "model")


def runtime_scorer(model: nn.Module) -> Any:
    """The ``runtime_scorer`` of ``model`` or of the model it wraps, or ``None``."""
    seen: set[int] = set()
    current: Any = model
    while isinstance(current, nn.Module) and id(current) not in seen:
        seen.add(id(current))
        scorer = getattr(current, "runtime_scorer", None)
        if scorer is not None:
            return scorer
        current = next(
            (
                getattr(current, a)
                for a in _WRAPPED
                if isinstance(getattr(current, a, None), nn.Module)
            ),
            None,
        )
    return None
