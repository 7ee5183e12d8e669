"""Attack losses: named, replaceable per-pixel objectives; registry :data:`LOSSES`.

Every loss is called as::

    loss(logits, labels, *, step, steps, ignore_index, targeted) -> scalar tensor

- ``logits`` ``[B, C, H, W]``; ``labels`` ``[B, H, W]`` int64: the ground truth, or the
  target mask for targeted attacks; pixels equal to ``ignore_index`` do not count.
- ``step`` is the 1-based iteration (``1 .. steps``); FGSM calls with ``step = steps = 1``.
- A loss that declares a ``clean_logits`` parameter also receives the model's logits on
  the clean images (the reference prediction, computed once per batch without
  gradients by :func:`~robustseg.attacks.steps.iterate` and FGSM), e.g. for a KL
  divergence to the clean prediction as in TRADES. Losses that do not declare it are
  never passed it (and cost no extra forward).
- The result is the per-pixel loss reduced (summed, then divided by the number of valid
  pixels of the batch) to a scalar the attack *ascends*. Targeted losses are negated, so
  ascending them moves predictions towards the target.

A loss may take the arguments it does not use as ``**unused``. A plugin adds a loss
without re-implementing any step, either with the decorator or with an entry point in
group ``robustseg.attack_losses``::

    >>> import torch
    >>> from robustseg.attacks.losses import LOSSES
    >>> with LOSSES.scope():
    ...     @LOSSES.register("ce-sum")
    ...     def ce_sum(logits, labels, *, ignore_index, targeted, **unused):
    ...         '''Summed cross-entropy.'''
    ...         loss = torch.nn.functional.cross_entropy(
    ...             logits, labels, ignore_index=ignore_index, reduction="sum")
    ...         return -loss if targeted else loss
    ...     "ce-sum" in LOSSES
    True

and then ``ATTACKS.create("pgd", loss="ce-sum")``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import torch
import torch.nn.functional as F
from torch import Tensor

from robustseg.registry import Registry

__all__ = ["LOSSES", "AttackLoss", "cospgd_loss", "cross_entropy_loss", "segpgd_loss"]


class AttackLoss(Protocol):
    """The call signature of an attack loss (see the module docstring).

    ``clean_logits`` is passed only to losses that declare it.
    """

    def __call__(
        self,
        logits: torch.Tensor,
        labels: torch.Tensor,
        *,
        step: int,
        steps: int,
        ignore_index: int,
        targeted: bool,
        clean_logits: torch.Tensor | None = None,
    ) -> torch.Tensor: ...


#: Attack losses by name; plugins add entries in group ``robustseg.attack_losses``.
LOSSES: Registry[Callable[..., torch.Tensor]] = Registry("attack_losses", singular="attack loss")


def _valid_count(labels: torch.Tensor, ignore_index: int) -> torch.Tensor:
    return (labels != ignore_index).sum().clamp_(min=1)


@LOSSES.register("ce", description="Pixel-wise cross-entropy, mean over valid pixels.")
def cross_entropy_loss(
    logits: torch.Tensor, labels: torch.Tensor, *, ignore_index: int, targeted: bool, **unused: Any
) -> torch.Tensor:
    """Pixel-wise cross-entropy averaged over the valid pixels of the batch.

    The loss of PGD (Madry et al. 2018) and FGSM (Goodfellow et al. 2015); equal to
    ``torch.nn.CrossEntropyLoss(ignore_index=...)`` and so to torchattacks' loss.

    Args:
        logits: ``[B, C, H, W]``.
        labels: ``[B, H, W]`` ground truth (or target, when ``targeted``).
        ignore_index: label value excluded from the mean.
        targeted: return ``-CE`` (ascending it descends CE towards the target).
        **unused: ``step`` and ``steps``, which CE does not use.

    Returns:
        A scalar tensor.
    """
    loss = F.cross_entropy(logits, labels, ignore_index=ignore_index)
    return -loss if targeted else loss


@LOSSES.register(
    "segpgd", description="SegPGD (Gu et al. 2022): CE re-weighted between fooled pixels."
)
def segpgd_loss(
    logits: Tensor, labels: Tensor, *, step: int, steps: int, ignore_index: int, targeted: bool
) -> Tensor:
    """The SegPGD loss (Gu et al., "SegPGD: An Effective and Efficient Adversarial Attack
    for Evaluating and Boosting Segmentation Robustness", ECCV 2022).

    ``L_t = [(1 - lam) * sum_{not fooled} CE + lam * sum_{fooled} CE] / N`` with
    ``lam = (t - 1) / (2 T)``: early steps push the pixels that are still classified
    correctly, later steps also keep the already fooled ones fooled. ``N`` is the number
    of valid pixels. Untargeted: "fooled" means ``argmax != label``. Targeted (labels are
    the target): "fooled" means ``argmax == target``; the weighted CE to the target is
    negated (minimised), as in the authors' code.

    Args:
        logits: ``[B, C, H, W]``.
        labels: ``[B, H, W]`` ground truth (or target, when ``targeted``).
        step: the 1-based step ``t``.
        steps: the number of steps ``T``.
        ignore_index: label value excluded from the loss.
        targeted: whether ``labels`` is a target to reach.

    Returns:
        A scalar tensor.
    """
    lam = (step - 1) / (2 * steps)
    ce = F.cross_entropy(logits, labels, ignore_index=ignore_index, reduction="none")
    hit = logits.detach().argmax(dim=1) == labels
    # Untargeted: correct (= not fooled) pixels weigh 1 - lam. Targeted: pixels already at
    # the target (= fooled) weigh lam.
    weight_hit, weight_miss = (lam, 1.0 - lam) if targeted else (1.0 - lam, lam)
    weight = torch.where(hit, weight_hit, weight_miss)
    loss = (weight * ce).sum() / _valid_count(labels, ignore_index)
    return -loss if targeted else loss


@LOSSES.register(
    "cospgd",
    description="CosPGD (Agnihotri & Keuper 2024): CE weighted by cos(softmax, one-hot).",
)
def cospgd_loss(
    logits: torch.Tensor, labels: torch.Tensor, *, ignore_index: int, targeted: bool, **unused: Any
) -> torch.Tensor:
    """The CosPGD loss (Agnihotri, Jung & Keuper, "CosPGD: an efficient white-box
    adversarial attack for pixel-wise prediction tasks", ICML 2024).

    Per-pixel CE weighted by the detached cosine similarity ``cos(softmax(z), onehot(y))``
    (which equals ``p_y / ||p||_2``), so pixels that are still confidently correct weigh
    most. Targeted: the weight is ``1 - cos(softmax(z), onehot(target))`` and the weighted
    CE to the target is negated (minimised), as in the authors' code. Reduced over the
    valid pixels.

    Args:
        logits: ``[B, C, H, W]``.
        labels: ``[B, H, W]`` ground truth (or target, when ``targeted``).
        ignore_index: label value excluded from the loss.
        targeted: whether ``labels`` is a target to reach.
        **unused: ``step`` and ``steps``, which CosPGD does not use.

    Returns:
        A scalar tensor.
    """
    ce = F.cross_entropy(logits, labels, ignore_index=ignore_index, reduction="none")
    with torch.no_grad():
        probs = logits.detach().softmax(dim=1)
        index = labels.clamp(0, logits.shape[1] - 1).unsqueeze(1)
        cos = probs.gather(1, index).squeeze(1) / probs.norm(dim=1).clamp_(min=1e-12)
        if targeted:
            cos = 1.0 - cos
    loss = (cos * ce).sum() / _valid_count(labels, ignore_index)
    return -loss if targeted else loss
