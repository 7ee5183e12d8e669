"""``at``: adversarial training (Madry et al. 2018), cross-entropy on adversarial images."""

from __future__ import annotations

import torch
from torch import nn

from robustseg.defenses.base import Defense, SampleIds
from robustseg.registry import DEFENSES

__all__ = ["AdversarialTraining"]


@DEFENSES.register("at", description="Adversarial training (Madry et al. 2018): CE on PGD images.")
class AdversarialTraining(Defense):
    """Adversarial training, Madry et al. 2018, "Towards Deep Learning Models Resistant to
    Adversarial Attacks".

    ``L = CE(f(x_adv), y)`` with ``x_adv`` found by the training attack, by default PGD in the
    L-inf ball of radius 0.01 (pixel space [0, 1]), 3 steps. The clean images are not used by
    the loss (one forward pass per step besides the attack's).

    Args:
        attack: the training attack (see :class:`~robustseg.defenses.base.Defense`).
        ignore_index: label of unlabeled pixels.

    Example:
        >>> from robustseg import DEFENSES
        >>> DEFENSES.create("at", attack={"name": "fgsm", "eps": 0.01}).name
        'at'
    """

    name = "at"

    def objective(
        self,
        model: nn.Module,
        images: torch.Tensor,
        labels: torch.Tensor,
        adv: torch.Tensor,
        *,
        sample_ids: SampleIds = None,
    ) -> dict[str, torch.Tensor]:
        """``CE(f(x_adv), y)``; logs ``ce_adv`` and ``total`` (see :meth:`Defense.loss`)."""
        ce_adv = self.ce(model(adv), labels)
        return {"ce_adv": ce_adv, "total": ce_adv}
