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
- A loss that declares a ``reduction`` parameter returns, with ``reduction="none"``, the
  per-pixel values ``[B, H, W]`` instead (zero at ignored pixels, signed like the scalar):
  APGD reduces them per image, from the one forward of its iteration. APGD calls a loss
  that does not declare it once per image slice of the logits (still no extra forward).
  Every built-in loss declares it; ``"mean"`` (the default) is the scalar above.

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

import math
from collections.abc import Sequence
from typing import Any, Protocol

import torch
import torch.nn.functional as F
from torch import Tensor

from robustseg.errors import ConfigError
from robustseg.metrics import predicted_labels
from robustseg.registry import LOSSES

__all__ = [
    "LOSSES",
    "REDUCTIONS",
    "AttackLoss",
    "balanced_masked_ce_loss",
    "cospgd_loss",
    "cross_entropy_loss",
    "inverse_frequency_weights",
    "js_loss",
    "masked_ce_loss",
    "segpgd_loss",
]

#: The values of a loss's ``reduction``: the scalar (``"mean"``) or per-pixel (``"none"``).
REDUCTIONS = ("mean", "none")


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


def _valid_count(labels: torch.Tensor, ignore_index: int) -> torch.Tensor:
    return (labels != ignore_index).sum().clamp_(min=1)


def _check_reduction(reduction: Any) -> str:
    if reduction not in REDUCTIONS:
        raise ConfigError(
            f"Expected argument `reduction` to be one of {', '.join(map(repr, REDUCTIONS))}, "
            f"but got {reduction!r}"
        )
    return str(reduction)


def _label_index(logits: Tensor, labels: Tensor) -> Tensor:
    """``labels`` as a gather index ``[B, 1, H, W]`` (ignored pixels clamped into range)."""
    return labels.clamp(0, logits.shape[1] - 1).unsqueeze(1)


def _reduce(
    per_pixel: Tensor, labels: Tensor, *, ignore_index: int, targeted: bool, reduction: str
) -> Tensor:
    """``per_pixel`` (zero at ignored pixels) as the signed scalar or the signed map."""
    if _check_reduction(reduction) == "mean":
        per_pixel = per_pixel.sum() / _valid_count(labels, ignore_index)
    return -per_pixel if targeted else per_pixel


@LOSSES.register("ce", description="Pixel-wise cross-entropy, mean over valid pixels.")
def cross_entropy_loss(
    logits: torch.Tensor,
    labels: torch.Tensor,
    *,
    ignore_index: int,
    targeted: bool,
    reduction: str = "mean",
    **unused: Any,
) -> torch.Tensor:
    """Pixel-wise cross-entropy averaged over the valid pixels of the batch.

    The loss of PGD (Madry et al. 2018) and FGSM (Goodfellow et al. 2015); equal to
    ``torch.nn.CrossEntropyLoss(ignore_index=...)`` and so to torchattacks' loss.

    Args:
        logits: ``[B, C, H, W]``.
        labels: ``[B, H, W]`` ground truth (or target, when ``targeted``).
        ignore_index: label value excluded from the mean.
        targeted: return ``-CE`` (ascending it descends CE towards the target).
        reduction: ``"mean"`` (a scalar) or ``"none"`` (per pixel, ``[B, H, W]``).
        **unused: ``step`` and ``steps``, which CE does not use.

    Returns:
        A scalar tensor (or the per-pixel map).
    """
    if _check_reduction(reduction) == "none":
        per_pixel = F.cross_entropy(logits, labels, ignore_index=ignore_index, reduction="none")
        return -per_pixel if targeted else per_pixel
    loss = F.cross_entropy(logits, labels, ignore_index=ignore_index)
    return -loss if targeted else loss


@LOSSES.register(
    "segpgd", description="SegPGD (Gu et al. 2022): CE re-weighted between fooled pixels."
)
def segpgd_loss(
    logits: Tensor,
    labels: Tensor,
    *,
    step: int,
    steps: int,
    ignore_index: int,
    targeted: bool,
    reduction: str = "mean",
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
        reduction: ``"mean"`` (a scalar) or ``"none"`` (per pixel, ``[B, H, W]``).

    Returns:
        A scalar tensor (or the per-pixel map).
    """
    lam = (step - 1) / (2 * steps)
    ce = F.cross_entropy(logits, labels, ignore_index=ignore_index, reduction="none")
    hit = predicted_labels(logits.detach()) == labels
    # Untargeted: correct (= not fooled) pixels weigh 1 - lam. Targeted: pixels already at
    # the target (= fooled) weigh lam.
    weight_hit, weight_miss = (lam, 1.0 - lam) if targeted else (1.0 - lam, lam)
    weight = torch.where(hit, weight_hit, weight_miss)
    return _reduce(
        weight * ce, labels, ignore_index=ignore_index, targeted=targeted, reduction=reduction
    )


@LOSSES.register(
    "cospgd",
    description="CosPGD (Agnihotri & Keuper 2024): CE weighted by cos(softmax, one-hot).",
)
def cospgd_loss(
    logits: torch.Tensor,
    labels: torch.Tensor,
    *,
    ignore_index: int,
    targeted: bool,
    reduction: str = "mean",
    **unused: Any,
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
        reduction: ``"mean"`` (a scalar) or ``"none"`` (per pixel, ``[B, H, W]``).
        **unused: ``step`` and ``steps``, which CosPGD does not use.

    Returns:
        A scalar tensor (or the per-pixel map).
    """
    ce = F.cross_entropy(logits, labels, ignore_index=ignore_index, reduction="none")
    with torch.no_grad():
        probs = logits.detach().softmax(dim=1)
        p_label = probs.gather(1, _label_index(logits, labels)).squeeze(1)
        cos = p_label / probs.norm(dim=1).clamp_(min=1e-12)
        if targeted:
            cos = 1.0 - cos
    return _reduce(
        cos * ce, labels, ignore_index=ignore_index, targeted=targeted, reduction=reduction
    )


# ----------------------------------------------------------------------------------------
# The losses of SEA (Croce, Singh & Hein 2024): masked CE, class-balanced masked CE, JS.


def _unfooled_ce(logits: Tensor, labels: Tensor, *, ignore_index: int, targeted: bool) -> Tensor:
    """Per-pixel CE on the pixels the attack has not won yet (zero elsewhere).

    Untargeted: pixels still classified correctly; targeted (``labels`` is the target):
    pixels not yet predicted as their target. The mask is detached.
    """
    ce = F.cross_entropy(logits, labels, ignore_index=ignore_index, reduction="none")
    at_label = predicted_labels(logits.detach()) == labels
    keep = (at_label if not targeted else ~at_label) & (labels != ignore_index)
    return ce * keep


@LOSSES.register(
    "masked-ce", description="SEA (Croce et al. 2024): CE over the pixels not fooled yet."
)
def masked_ce_loss(
    logits: Tensor,
    labels: Tensor,
    *,
    ignore_index: int,
    targeted: bool,
    reduction: str = "mean",
    **unused: Any,
) -> Tensor:
    """Masked cross-entropy (Croce, Singh & Hein, "Towards Reliable Evaluation and Fast
    Training of Robust Semantic Segmentation Models", ECCV 2024).

    Per-pixel CE counted only on the pixels that are still classified correctly, so the
    attack spends no effort on pixels it has already flipped. Targeted (``labels`` is the
    target): CE to the target on the pixels not yet predicted as their target, negated.
    Reduced over the valid pixels of the batch.

    Args:
        logits, labels, ignore_index, targeted, reduction: as for every loss (module
            docstring); ``labels`` is the target when ``targeted``.
        **unused: ``step`` and ``steps``.

    Returns:
        A scalar tensor (or the per-pixel map).
    """
    per_pixel = _unfooled_ce(logits, labels, ignore_index=ignore_index, targeted=targeted)
    return _reduce(
        per_pixel, labels, ignore_index=ignore_index, targeted=targeted, reduction=reduction
    )


def inverse_frequency_weights(labels: Tensor, num_classes: int, *, ignore_index: int) -> Tensor:
    """Per image, class weights from the inverse frequency of its labels: ``[B, C]``.

    ``w[i, c] = n_i / (K_i * n_ic)`` where ``n_ic`` counts the valid pixels of class ``c``
    in image ``i``, ``n_i`` all its valid pixels and ``K_i`` the classes present in it;
    absent classes weigh 0. Every present class then carries the same total weight
    (``n_i / K_i``) and the weighted pixels sum to ``n_i``, as unweighted ones do.
    Computed per image, so an image's loss does not depend on its batch-mates.

    Example:
        >>> inverse_frequency_weights(torch.tensor([[[0, 0, 0, 1]]]), 3, ignore_index=255)
        tensor([[0.6667, 2.0000, 0.0000]])
    """
    valid = labels != ignore_index
    one_hot = F.one_hot(labels.clamp(0, num_classes - 1), num_classes) * valid.unsqueeze(-1)
    counts = one_hot.flatten(1, 2).sum(dim=1).to(torch.float32)  # [B, C]
    present = (counts > 0).sum(dim=1, keepdim=True).clamp(min=1)
    total = counts.sum(dim=1, keepdim=True)
    return torch.where(counts > 0, total / (present * counts.clamp(min=1)), 0.0)


def _check_class_weights(class_weights: Any, num_classes: int, like: Tensor) -> Tensor:
    weights = torch.as_tensor(class_weights, dtype=like.dtype, device=like.device).flatten()
    if weights.numel() != num_classes:
        raise ConfigError(
            f"Expected argument `class_weights` to hold one weight per class ({num_classes}), "
            f"but got {weights.numel()}",
            hint="give the weights in the order of the model's classes",
        )
    return weights


@LOSSES.register(
    "balanced-masked-ce",
    description="SEA (Croce et al. 2024): masked CE weighted by inverse class frequency.",
)
def balanced_masked_ce_loss(
    logits: Tensor,
    labels: Tensor,
    *,
    ignore_index: int,
    targeted: bool,
    reduction: str = "mean",
    class_weights: Tensor | Sequence[float] | None = None,
    **unused: Any,
) -> Tensor:
    """Class-balanced masked cross-entropy (Croce, Singh & Hein, ECCV 2024).

    :func:`masked_ce_loss` with each pixel's CE weighted by its class's weight, so that
    rare classes, which count as much as common ones in mIoU, are attacked as hard. The
    weights are the inverse class frequencies of each image's own labels
    (:func:`inverse_frequency_weights`; the authors use fixed weights from the inverse
    frequencies of the dataset), or ``class_weights`` when given (one per class, for
    example dataset-level frequencies). Targeted: the frequencies of the target mask.

    Args:
        logits, labels, ignore_index, targeted, reduction: as for every loss (module
            docstring); ``labels`` is the target when ``targeted``.
        class_weights: ``C`` non-negative weights, or ``None`` for the per-image ones.
        **unused: ``step`` and ``steps``.

    Returns:
        A scalar tensor (or the per-pixel map).

    Raises:
        ConfigError: ``class_weights`` of a length other than the number of classes.
    """
    num_classes = logits.shape[1]
    per_pixel = _unfooled_ce(logits, labels, ignore_index=ignore_index, targeted=targeted)
    index = labels.clamp(0, num_classes - 1)
    if class_weights is None:
        weights = inverse_frequency_weights(labels, num_classes, ignore_index=ignore_index)
        pixel_weights = weights.to(per_pixel.dtype).gather(1, index.flatten(1)).view_as(labels)
    else:
        pixel_weights = _check_class_weights(class_weights, num_classes, per_pixel)[index]
    return _reduce(
        per_pixel * pixel_weights,
        labels,
        ignore_index=ignore_index,
        targeted=targeted,
        reduction=reduction,
    )


@LOSSES.register(
    "js", description="SEA (Croce et al. 2024): Jensen-Shannon divergence to the one-hot label."
)
def js_loss(
    logits: Tensor,
    labels: Tensor,
    *,
    ignore_index: int,
    targeted: bool,
    reduction: str = "mean",
    **unused: Any,
) -> Tensor:
    """Jensen-Shannon divergence between ``softmax(logits)`` and the one-hot label, per
    pixel (Croce, Singh & Hein, ECCV 2024).

    ``JS(p, q) = (KL(p || m) + KL(q || m)) / 2`` with ``m = (p + q) / 2``; for a one-hot
    ``q`` it depends on the label's probability ``p_y`` only:
    ``JS = ln 2 + (p_y ln p_y - (1 + p_y) ln(1 + p_y)) / 2``, in ``[0, ln 2]``: 0 at a
    perfect prediction, ``ln 2`` when the label has probability 0. Unlike CE it is
    bounded, so confidently wrong pixels stop pulling on the gradient. Targeted: the
    divergence to the one-hot target, negated. Natural logarithms; reduced over the
    valid pixels.

    Args:
        logits, labels, ignore_index, targeted, reduction: as for every loss (module
            docstring); ``labels`` is the target when ``targeted``.
        **unused: ``step`` and ``steps``.

    Returns:
        A scalar tensor (or the per-pixel map).
    """
    log_p = logits.log_softmax(dim=1).gather(1, _label_index(logits, labels)).squeeze(1)
    p = log_p.exp()
    js = math.log(2.0) + 0.5 * (p * log_p - (1.0 + p) * torch.log1p(p))
    per_pixel = js.clamp(min=0.0) * (labels != ignore_index)
    return _reduce(
        per_pixel, labels, ignore_index=ignore_index, targeted=targeted, reduction=reduction
    )
