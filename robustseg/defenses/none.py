"""``none``: standard training, cross-entropy on clean images only."""

from __future__ import annotations

import torch
from torch import nn

from robustseg.defenses.base import Defense, SampleIds
from robustseg.registry import DEFENSES

__all__ = ["NoDefense"]


@DEFENSES.register("none", description="No defense: cross-entropy on clean images.")
class NoDefense(Defense):
    """No defense, the baseline: ``L = CE(f(x), y)`` on the clean batch.

    Pixel-wise cross-entropy over the non-ignored pixels. There is no threat model and no
    training attack: an ``attack`` argument is accepted (so a grid can pass the same one to
    every defense) but ignored, and ``describe()["attack"]`` is ``None``.

    Args:
        attack: ignored.
        ignore_index: label of unlabeled pixels.

    Example:
        >>> from robustseg import DEFENSES
        >>> DEFENSES.create("none").describe()
        {'name': 'none', 'ignore_index': 255, 'attack': None}
    """

    name = "none"
    uses_attack = False

    def objective(
        self,
        model: nn.Module,
        images: torch.Tensor,
        labels: torch.Tensor,
        adv: torch.Tensor,
        *,
        sample_ids: SampleIds = None,
    ) -> dict[str, torch.Tensor]:
        """``CE(f(x), y)``; logs ``ce_clean`` and ``total`` (see :meth:`Defense.loss`)."""
        ce_clean = self.ce(model(images), labels)
        return {"ce_clean": ce_clean, "total": ce_clean}
