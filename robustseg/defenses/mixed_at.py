"""``mixed-at``: a weighted sum of clean and adversarial cross-entropy on the same batch."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from robustseg.defenses.base import Defense, SampleIds
from robustseg.registry import DEFENSES
from robustseg.validation import check_float

if TYPE_CHECKING:
    from robustseg.attacks.base import Attack

__all__ = ["MixedAdversarialTraining"]


@DEFENSES.register(
    "mixed-at", description="Mixed adversarial training: w*CE(clean) + (1-w)*CE(adv)."
)
class MixedAdversarialTraining(Defense):
    """Mixed adversarial training (Goodfellow et al. 2015, "Explaining and Harnessing
    Adversarial Examples"; Kannan et al. 2018, "Adversarial Logit Pairing").

    ``L = w * CE(f(x), y) + (1 - w) * CE(f(x_adv), y)`` on the clean batch and its adversarial
    counterpart, ``x_adv`` from the training attack (default PGD, L-inf, eps 0.01 in pixel
    space, 3 steps). Two forward passes per step besides the attack's, one clean, one
    adversarial, both in train mode (BatchNorm statistics are updated by both). Both terms
    are computed and logged even when ``w`` is 0 or 1.

    Args:
        clean_weight: ``w`` in [0, 1] (default 0.5). ``w = 1`` is ``none``'s loss, ``w = 0``
            is ``at``'s.
        attack: the training attack (see :class:`~robustseg.defenses.base.Defense`).
        ignore_index: label of unlabeled pixels.

    Raises:
        ConfigError: ``clean_weight`` outside [0, 1].
    """

    name = "mixed-at"

    def __init__(
        self,
        *,
        clean_weight: float = 0.5,
        attack: Attack | Mapping[str, Any] | str | None = None,
        ignore_index: int = 255,
    ) -> None:
        self.clean_weight = check_float("clean_weight", clean_weight, low=0.0, high=1.0)
        super().__init__(attack=attack, ignore_index=ignore_index)

    def params(self) -> dict[str, Any]:
        """``clean_weight`` and ``ignore_index``."""
        return {"clean_weight": self.clean_weight, **super().params()}

    def objective(
        self,
        model: nn.Module,
        images: torch.Tensor,
        labels: torch.Tensor,
        adv: torch.Tensor,
        *,
        sample_ids: SampleIds = None,
    ) -> dict[str, torch.Tensor]:
        """``w CE(clean) + (1-w) CE(adv)``; logs ``ce_clean``, ``ce_adv``, ``total``."""
        ce_clean = self.ce(model(images), labels)
        ce_adv = self.ce(model(adv), labels)
        total = self.clean_weight * ce_clean + (1.0 - self.clean_weight) * ce_adv
        return {"ce_clean": ce_clean, "ce_adv": ce_adv, "total": total}
