"""Segmentation metrics from confusion matrices accumulated over a whole dataset.

mIoU is computed from one confusion matrix over the whole test set (dataset-level, like
torchmetrics' ``MulticlassJaccardIndex(average="macro")``), not as a mean of per-image
scores. Pixels whose label is ``ignore_index`` count nowhere. A class that appears neither in
the labels nor in the predictions has no defined IoU and is left out of the mean.

Beside it, as strong evaluations report them: the pixel accuracy (aAcc), the mean class
accuracy (mAcc: the mean over the classes present in the labels of each class's recall) and
the mean per-image mIoU (:func:`mean_image_miou`: each image's own mIoU, averaged over the
images).

Rows of a confusion matrix are true classes, columns predicted classes.

Example:
    >>> import torch
    >>> target = torch.tensor([[[0, 0, 1, 255]]])
    >>> pred = torch.tensor([[[0, 1, 1, 0]]])
    >>> cm = ConfusionMatrix(num_classes=2)
    >>> _ = cm.update(pred, target)
    >>> cm.matrix.tolist()
    [[1, 1], [0, 1]]
    >>> round(cm.scores().miou, 4)
    0.5
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

from robustseg.errors import ConfigError

__all__ = [
    "ConfusionMatrix",
    "SegmentationScores",
    "accuracy_per_class",
    "confusion_matrix",
    "iou_per_class",
    "mean_class_accuracy",
    "mean_image_miou",
    "mean_iou",
    "per_image_confusion",
    "per_image_miou",
    "predicted_labels",
    "scores_from_confusion",
]


def predicted_labels(logits: torch.Tensor) -> torch.Tensor:
    """The predicted class of each pixel: ``[B, H, W]`` of logits ``[B, C, H, W]``.

    The same indices as ``logits.argmax(dim=1)`` (the first maximum; NaN counts as the
    maximum), computed with ``torch.max``, which on CPU reduces the class axis many times
    faster than ``argmax`` does.
    """
    return logits.max(dim=1).indices


def _as_labels(prediction: torch.Tensor, num_classes: int) -> torch.Tensor:
    if prediction.is_floating_point():
        if prediction.ndim != 4 or prediction.shape[1] != num_classes:
            raise ConfigError(
                f"Expected logits of shape [B, {num_classes}, H, W], "
                f"but got {list(prediction.shape)}"
            )
        return predicted_labels(prediction)
    return prediction


def per_image_confusion(
    prediction: torch.Tensor, target: torch.Tensor, num_classes: int, ignore_index: int = 255
) -> torch.Tensor:
    """One confusion matrix per image: int64 ``[B, C, C]`` (rows true, columns predicted).

    Args:
        prediction: logits ``[B, C, H, W]`` or predicted labels ``[B, H, W]``.
        target: labels ``[B, H, W]`` with values in ``0..C-1`` or ``ignore_index``.
        num_classes: ``C``.
        ignore_index: label value that is not counted.

    Raises:
        ConfigError: shapes that do not match, or label values outside the classes.
    """
    labels = _as_labels(prediction, num_classes)
    if labels.shape != target.shape or target.ndim != 3:
        raise ConfigError(
            f"Expected predictions and targets of the same shape [B, H, W], but got "
            f"{list(labels.shape)} and {list(target.shape)}"
        )
    target = target.to(labels.device).long()
    valid = target != ignore_index
    bad = valid & ((target < 0) | (target >= num_classes))
    if bool(bad.any()):
        values = sorted({int(v) for v in target[bad].unique().tolist()})[:10]
        raise ConfigError(
            f"Expected target values in [0, {num_classes}) or {ignore_index}, but found {values}"
        )
    batch = target.shape[0]
    # Index (image, true, predicted) flattened; one bincount for the whole batch.
    offsets = (
        torch.arange(batch, device=target.device).view(batch, 1, 1) * num_classes * num_classes
    )
    index = offsets + target.clamp(0, num_classes - 1) * num_classes + labels.long()
    # Ignored pixels go to one extra bin, dropped after (faster than masking them out).
    cells = batch * num_classes * num_classes
    counts = torch.bincount(torch.where(valid, index, cells).flatten(), minlength=cells + 1)
    return counts[:cells].view(batch, num_classes, num_classes)


def confusion_matrix(
    prediction: torch.Tensor, target: torch.Tensor, num_classes: int, ignore_index: int = 255
) -> torch.Tensor:
    """The confusion matrix ``[C, C]`` of a batch (summed over images)."""
    return per_image_confusion(prediction, target, num_classes, ignore_index).sum(dim=0)


def iou_per_class(matrix: torch.Tensor) -> torch.Tensor:
    """IoU of each class from a ``[C, C]`` (or ``[..., C, C]``) matrix; NaN where undefined."""
    matrix = matrix.double()
    intersection = matrix.diagonal(dim1=-2, dim2=-1)
    union = matrix.sum(dim=-1) + matrix.sum(dim=-2) - intersection
    return torch.where(union > 0, intersection / union.clamp_min(1), torch.nan)


def mean_iou(matrix: torch.Tensor) -> torch.Tensor:
    """Mean IoU over the classes with a defined IoU (``[..., C, C]`` -> ``[...]``).

    Returns NaN where no class is present at all (an image with only ignored pixels).
    """
    return iou_per_class(matrix).nanmean(dim=-1)


def per_image_miou(matrices: torch.Tensor) -> torch.Tensor:
    """Per-image mIoU from per-image confusion matrices ``[N, C, C]`` -> ``[N]``."""
    return mean_iou(matrices)


def mean_image_miou(matrices: torch.Tensor) -> float:
    """The mean over images of each image's own mIoU, from per-image matrices ``[N, C, C]``.

    An image's mIoU averages the classes with a defined IoU in that image (in its labels or
    its predictions); an image without any counted pixel has none and is left out.

    Args:
        matrices: per-image confusion matrices (:func:`per_image_confusion`).

    Returns:
        The mean, or NaN when no image has a defined mIoU (or there is no image).

    Raises:
        ConfigError: ``matrices`` is not of shape ``[N, C, C]``.

    Example:
        >>> import torch
        >>> perfect = torch.tensor([[2, 0], [0, 0]])  # class 1 absent: left out
        >>> half = torch.tensor([[1, 1], [0, 2]])  # IoU 0.5 and 2/3
        >>> round(mean_image_miou(torch.stack([perfect, half])), 4)
        0.7917
    """
    if matrices.ndim != 3 or matrices.shape[1] != matrices.shape[2]:
        raise ConfigError(
            "Expected argument `matrices` to be per-image confusion matrices [N, C, C], "
            f"but got shape {list(matrices.shape)}"
        )
    scores = per_image_miou(matrices)
    defined = scores[~scores.isnan()]
    return float(defined.mean()) if defined.numel() else float("nan")


def accuracy_per_class(matrix: torch.Tensor) -> torch.Tensor:
    """The accuracy (recall) of each true class: diagonal / row sum, NaN where a class has no
    labelled pixel (``[..., C, C]`` -> ``[..., C]``)."""
    matrix = matrix.double()
    total = matrix.sum(dim=-1)
    return torch.where(total > 0, matrix.diagonal(dim1=-2, dim2=-1) / total.clamp_min(1), torch.nan)


def mean_class_accuracy(matrix: torch.Tensor) -> torch.Tensor:
    """mAcc: the mean of :func:`accuracy_per_class` over the classes present in the labels
    (``[..., C, C]`` -> ``[...]``; NaN where no pixel is labelled)."""
    return accuracy_per_class(matrix).nanmean(dim=-1)


@dataclass
class SegmentationScores:
    """The scores of one evaluation.

    Attributes:
        miou: dataset-level mean IoU.
        per_class_iou: IoU per class name (NaN where the class never occurs).
        pixel_accuracy: correctly classified valid pixels / valid pixels (aAcc).
        obstacle_as_free: for free-space data, the fraction of non-free pixels predicted as
            free (the failure that makes a robot drive into things); ``None`` otherwise.
        free_as_obstacle: the fraction of free pixels predicted as not free; ``None``
            otherwise.
        num_pixels: valid (non-ignored) pixels counted.
        mean_class_accuracy: the mean over the classes present in the labels of the share
            of their pixels predicted as that class (mAcc).
    """

    miou: float
    per_class_iou: dict[str, float] = field(default_factory=dict)
    pixel_accuracy: float = float("nan")
    obstacle_as_free: float | None = None
    free_as_obstacle: float | None = None
    num_pixels: int = 0
    mean_class_accuracy: float = float("nan")

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (NaN kept as float NaN)."""
        return asdict(self)


def scores_from_confusion(
    matrix: torch.Tensor,
    class_names: Sequence[str] | None = None,
    free_class: int | None = None,
) -> SegmentationScores:
    """Scores from a dataset-level confusion matrix ``[C, C]``.

    Args:
        matrix: rows true classes, columns predicted classes.
        class_names: names of the classes (default ``"0"``, ``"1"``, ...).
        free_class: index of the free-space class, for the safety rates.
    """
    matrix = matrix.detach().cpu().long()
    num_classes = matrix.shape[0]
    names = list(class_names) if class_names is not None else [str(i) for i in range(num_classes)]
    if len(names) != num_classes:
        raise ConfigError(f"Expected {num_classes} class names, but got {len(names)}")
    iou = iou_per_class(matrix)
    total = int(matrix.sum())
    correct = int(matrix.diagonal().sum())
    scores = SegmentationScores(
        miou=float(iou.nanmean()) if bool((~iou.isnan()).any()) else float("nan"),
        per_class_iou={name: float(v) for name, v in zip(names, iou.tolist(), strict=True)},
        pixel_accuracy=correct / total if total else float("nan"),
        num_pixels=total,
        mean_class_accuracy=float(mean_class_accuracy(matrix)),
    )
    if free_class is not None:
        others = [c for c in range(num_classes) if c != free_class]
        obstacle_total = int(matrix[others].sum())
        free_total = int(matrix[free_class].sum())
        obstacle_free = int(matrix[others][:, free_class].sum())
        free_obstacle = free_total - int(matrix[free_class, free_class])
        scores.obstacle_as_free = obstacle_free / obstacle_total if obstacle_total else float("nan")
        scores.free_as_obstacle = free_obstacle / free_total if free_total else float("nan")
    return scores


class ConfusionMatrix:
    """A dataset-level confusion matrix, accumulated batch by batch.

    Args:
        num_classes: number of classes ``C``.
        ignore_index: label value that is not counted.
        device: where the matrix lives (default: that of the first update).
    """

    def __init__(
        self, num_classes: int, ignore_index: int = 255, device: torch.device | str | None = None
    ) -> None:
        if not isinstance(num_classes, int) or num_classes < 1:
            raise ConfigError(
                f"Expected argument `num_classes` to be a positive int, but got {num_classes!r}"
            )
        self.num_classes = num_classes
        self.ignore_index = ignore_index
        self.matrix = torch.zeros(num_classes, num_classes, dtype=torch.long, device=device)

    def update(self, prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Add a batch; returns its per-image matrices ``[B, C, C]`` for per-image scores."""
        per_image = per_image_confusion(prediction, target, self.num_classes, self.ignore_index)
        if self.matrix.device != per_image.device:
            self.matrix = self.matrix.to(per_image.device)
        self.matrix += per_image.sum(dim=0)
        return per_image

    def merge(self, other: ConfusionMatrix) -> None:
        """Add another matrix of the same classes (for example, from another shard)."""
        if other.num_classes != self.num_classes:
            raise ConfigError(
                f"Cannot merge confusion matrices of {other.num_classes} and "
                f"{self.num_classes} classes"
            )
        self.matrix += other.matrix.to(self.matrix.device)

    def all_reduce(self) -> None:
        """Sum the matrix over all ranks of an initialised ``torch.distributed`` group (exact)."""
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            dist.all_reduce(self.matrix, op=dist.ReduceOp.SUM)

    def reset(self) -> None:
        """Set all counts to zero."""
        self.matrix.zero_()

    def scores(
        self, class_names: Sequence[str] | None = None, free_class: int | None = None
    ) -> SegmentationScores:
        """The scores of everything accumulated so far."""
        return scores_from_confusion(self.matrix, class_names, free_class)
