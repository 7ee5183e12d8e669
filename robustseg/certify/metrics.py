"""Certified segmentation metrics, from per-image confusion-like counts.

A certified prediction holds a class or :data:`~robustseg.certify.base.ABSTAIN` per pixel.
Its counts against the labels are a confusion matrix with one more column,
``[C, C + 1]`` (rows true classes, columns certified classes, the last column abstained
pixels), per image ``[N, C, C + 1]`` (:func:`certified_confusion`); pixels labelled
``ignore_index`` count nowhere. Summed over images (or cached per image and summed
later, like every bench cell) they give :func:`certified_scores`:

- **certified mIoU**: the mean over classes of ``TP / (TP + FN + FP)`` where an abstained
  pixel is a false negative of its true class (it counts as wrong) and a false positive of
  no class. Classes that occur neither in the labels nor in the certified predictions are
  left out, as in :func:`robustseg.metrics.scores_from_confusion`. (The SegCertify paper's
  script averages an extra "abstain class" of IoU 0 into the mean; robustseg does not.)
- **certified pixel accuracy**: pixels certified as their true class / labelled pixels.
- **abstain rate**: abstained pixels / labelled pixels.
- with a free-space class (``free_class``): the **certified obstacle-as-free rate**
  (obstacle pixels certified as free / obstacle pixels: with probability >= 1 - alpha the
  smoothed model calls them free under every perturbation within the radius: a failure
  the certificate cannot remove, only bound), the **certified free-space recall** (free
  pixels certified free / free pixels: floor the robot may use whatever the perturbation)
  and the **obstacle-as-free bound** (obstacle pixels *not* certified as an obstacle class /
  obstacle pixels: the most obstacle pixels a perturbation within the radius could make the
  smoothed model call free, since only those certified as an obstacle class are safe).
- **smoothed mIoU**: the plain mIoU of the smoothed model's majority class (no abstain),
  from an ordinary confusion matrix ``[C, C]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

from robustseg.certify.base import ABSTAIN
from robustseg.errors import ConfigError
from robustseg.metrics import iou_per_class, per_image_confusion

__all__ = ["CertifiedScores", "certified_confusion", "certified_scores"]


def certified_confusion(
    prediction: torch.Tensor, target: torch.Tensor, num_classes: int, ignore_index: int = 255
) -> torch.Tensor:
    """Per-image counts ``[B, C, C + 1]`` (int64) of certified predictions against labels.

    Args:
        prediction: ``[B, H, W]`` certified classes in ``0 .. C - 1`` or ``ABSTAIN``.
        target: labels ``[B, H, W]`` in ``0 .. C - 1`` or ``ignore_index``.
        num_classes: ``C``.
        ignore_index: label value that is not counted.

    Raises:
        ConfigError: shapes that differ, labels outside the classes, or predictions that are
            neither a class nor ``ABSTAIN``.
    """
    if prediction.shape != target.shape or prediction.ndim != 3:
        raise ConfigError(
            f"Expected certified predictions and labels of the same shape [B, H, W], but got "
            f"{list(prediction.shape)} and {list(target.shape)}"
        )
    target = target.to(prediction.device).long()
    valid = target != ignore_index
    if bool((valid & ((target < 0) | (target >= num_classes))).any()):
        raise ConfigError(f"Expected label values in [0, {num_classes}) or {ignore_index}")
    abstained = prediction == ABSTAIN
    bad = ~abstained & ((prediction < 0) | (prediction >= num_classes))
    if bool(bad.any()):
        raise ConfigError(
            f"Expected certified predictions in [0, {num_classes}) or ABSTAIN ({ABSTAIN}), "
            f"but found {sorted({int(v) for v in prediction[bad].unique()[:10].tolist()})}"
        )
    columns = torch.where(abstained, num_classes, prediction.long())
    wide = per_image_confusion(columns, target, num_classes + 1, ignore_index)
    return wide[:, :num_classes, :]


@dataclass
class CertifiedScores:
    """The certified scores of one radius (see the module for each definition).

    Attributes:
        radius: the L2 radius (pixel space) the pixels are certified at.
        certified_miou: mIoU with abstained pixels counted as wrong.
        certified_per_class_iou: that IoU per class name (NaN where undefined).
        certified_pixel_accuracy: pixels certified as their true class / labelled pixels.
        abstain_rate: abstained pixels / labelled pixels.
        certified_obstacle_as_free: obstacle pixels certified free / obstacle pixels
            (``None`` without a free class).
        certified_free_recall: free pixels certified free / free pixels (``None`` without).
        obstacle_as_free_bound: obstacle pixels not certified as an obstacle class /
            obstacle pixels (``None`` without a free class).
        smoothed_miou: the smoothed model's plain mIoU (NaN when not given).
        num_pixels: labelled pixels counted.
    """

    radius: float
    certified_miou: float
    certified_per_class_iou: dict[str, float] = field(default_factory=dict)
    certified_pixel_accuracy: float = math.nan
    abstain_rate: float = math.nan
    certified_obstacle_as_free: float | None = None
    certified_free_recall: float | None = None
    obstacle_as_free_bound: float | None = None
    smoothed_miou: float = math.nan
    num_pixels: int = 0

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (NaN kept as float NaN)."""
        return asdict(self)


def _ratio(part: int, whole: int) -> float:
    return part / whole if whole else math.nan


def _check_counts(matrix: torch.Tensor) -> torch.Tensor:
    if matrix.ndim != 2 or matrix.shape[1] != matrix.shape[0] + 1:
        raise ConfigError(
            "Expected argument `matrix` to be certified counts [C, C + 1] (sum the per-image "
            f"counts of certified_confusion over images), but got shape {list(matrix.shape)}"
        )
    return matrix.detach().cpu().long()


def certified_scores(
    matrix: torch.Tensor,
    *,
    radius: float,
    smoothed: torch.Tensor | None = None,
    class_names: Sequence[str] | None = None,
    free_class: int | None = None,
) -> CertifiedScores:
    """The certified scores of summed counts ``[C, C + 1]`` (:func:`certified_confusion`).

    Args:
        matrix: rows true classes, columns certified classes and (last) abstained pixels.
        radius: the radius the counts are certified at (recorded in the scores).
        smoothed: the smoothed model's plain confusion matrix ``[C, C]``, for
            ``smoothed_miou``.
        class_names: the class names (default ``"0"``, ``"1"``, ...).
        free_class: the free-space class, for the free-space rates.

    Raises:
        ConfigError: a matrix that is not ``[C, C + 1]``, or names of another count.
    """
    matrix = _check_counts(matrix)
    classes = matrix.shape[0]
    names = list(class_names) if class_names is not None else [str(i) for i in range(classes)]
    if len(names) != classes:
        raise ConfigError(f"Expected {classes} class names, but got {len(names)}")
    # IoU of each class: a square matrix with the abstain column folded in as an extra
    # predicted "class" that no label has (so it adds to false negatives only).
    square = torch.cat([matrix, torch.zeros(1, classes + 1, dtype=matrix.dtype)])
    iou = iou_per_class(square)[:classes]
    total = int(matrix.sum())
    scores = CertifiedScores(
        radius=float(radius),
        certified_miou=float(iou.nanmean()) if bool((~iou.isnan()).any()) else math.nan,
        certified_per_class_iou={n: float(v) for n, v in zip(names, iou.tolist(), strict=True)},
        certified_pixel_accuracy=_ratio(int(matrix.diagonal().sum()), total),
        abstain_rate=_ratio(int(matrix[:, classes].sum()), total),
        num_pixels=total,
    )
    if smoothed is not None:
        plain = iou_per_class(smoothed.detach().cpu().long())
        scores.smoothed_miou = float(plain.nanmean()) if bool((~plain.isnan()).any()) else math.nan
    if free_class is not None:
        _free_space(scores, matrix, free_class)
    return scores


def _free_space(scores: CertifiedScores, matrix: torch.Tensor, free: int) -> None:
    classes = matrix.shape[0]
    if not 0 <= free < classes:
        raise ConfigError(f"Expected argument `free_class` in [0, {classes}), but got {free}")
    obstacles = [c for c in range(classes) if c != free]
    obstacle_total = int(matrix[obstacles].sum())
    as_free = int(matrix[obstacles, free].sum())
    as_obstacle = int(matrix[obstacles][:, obstacles].sum())
    scores.certified_obstacle_as_free = _ratio(as_free, obstacle_total)
    scores.certified_free_recall = _ratio(int(matrix[free, free]), int(matrix[free].sum()))
    scores.obstacle_as_free_bound = _ratio(obstacle_total - as_obstacle, obstacle_total)
