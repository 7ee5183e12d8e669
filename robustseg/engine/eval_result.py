"""What :func:`robustseg.engine.evaluate` returns: :class:`EvalResult`, scores and per image."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from robustseg.errors import ConfigError
from robustseg.metrics import per_image_miou, scores_from_confusion

__all__ = ["EvalResult"]


@dataclass
class EvalResult:
    """The scores of one evaluation (one model, one dataset split, one attack or none).

    Attributes:
        miou: mean IoU from the confusion matrix summed over the whole dataset.
        per_class_iou: IoU per class name (NaN where a class never occurs).
        pixel_accuracy: correct valid pixels / valid pixels.
        obstacle_as_free: free-space data only: fraction of obstacle (non-free) pixels
            predicted free, the failure that drives a robot into things; else ``None``.
        free_as_obstacle: free-space data only: fraction of free pixels predicted not free.
        per_image_miou: mIoU of each image (NaN for an image with only ignored pixels), in
            dataset order.
        n_images: number of images evaluated.
        seconds: wall time of the evaluation.
        confusion: the dataset-level confusion matrix ``[C, C]`` (rows true, columns
            predicted), int64.
        per_image_confusion: one confusion matrix per image ``[N, C, C]``, int64: the sum over
            images is ``confusion``; :meth:`worst_case` combines several results per image.
        class_names: the dataset's class names.
        free_class: the dataset's free-space class, or ``None``.
        attack: the attack's ``describe()``, or ``None`` for a clean evaluation.
        predictions: with ``keep_predictions=True``, the predicted labels ``[N, H, W]``
            (uint8 when there are at most 256 classes), else ``None``.
        inputs: with ``keep_inputs=True``, the images the model was scored on ``[N, 3, H, W]``
            (float32 on the CPU; the adversarial images under an attack), else ``None``.
            Both are ``None`` too when the images have different sizes.
        runtime_per_image_confusion: with a model scored on its deployed runtime too
            (``score_with``), the runtime's per-image confusion matrices of the same images
            ``[N, C, C]`` (the scores above are the torch model's), else ``None``.
        scored_with: the runtime's name (``"onnxruntime"``), or ``None``.
    """

    miou: float
    per_class_iou: dict[str, float]
    pixel_accuracy: float
    obstacle_as_free: float | None
    free_as_obstacle: float | None
    per_image_miou: list[float]
    n_images: int
    seconds: float
    confusion: torch.Tensor
    per_image_confusion: torch.Tensor
    class_names: tuple[str, ...]
    free_class: int | None = None
    attack: dict[str, Any] | None = None
    predictions: torch.Tensor | None = field(default=None, repr=False)
    inputs: torch.Tensor | None = field(default=None, repr=False)
    runtime_per_image_confusion: torch.Tensor | None = field(default=None, repr=False)
    scored_with: str | None = None

    @classmethod
    def from_confusion(
        cls,
        per_image: torch.Tensor,
        *,
        class_names: Sequence[str],
        free_class: int | None = None,
        attack: dict[str, Any] | None = None,
        seconds: float = 0.0,
        predictions: torch.Tensor | None = None,
        inputs: torch.Tensor | None = None,
    ) -> EvalResult:
        """Build a result from per-image confusion matrices ``[N, C, C]``.

        Args:
            per_image: the confusion matrix of each image, rows true, columns predicted.
            class_names: the dataset's class names.
            free_class: the dataset's free-space class, or ``None``.
            attack: the attack's ``describe()``, or ``None`` for clean images.
            seconds: wall time of the evaluation.
            predictions: the predicted labels to keep, or ``None``.
            inputs: the scored images to keep, or ``None``.

        Returns:
            The result with the dataset-level and per-image scores.
        """
        per_image = per_image.detach().cpu().long()
        total = per_image.sum(dim=0)
        scores = scores_from_confusion(total, class_names, free_class)
        return cls(
            miou=scores.miou,
            per_class_iou=scores.per_class_iou,
            pixel_accuracy=scores.pixel_accuracy,
            obstacle_as_free=scores.obstacle_as_free,
            free_as_obstacle=scores.free_as_obstacle,
            per_image_miou=[float(v) for v in per_image_miou(per_image).tolist()]
            if per_image.shape[0]
            else [],
            n_images=int(per_image.shape[0]),
            seconds=seconds,
            confusion=total,
            per_image_confusion=per_image,
            class_names=tuple(class_names),
            free_class=free_class,
            attack=attack,
            predictions=predictions,
            inputs=inputs,
        )

    @classmethod
    def worst_case(cls, results: Sequence[EvalResult]) -> EvalResult:
        """The per-image worst case over several evaluations of the same images.

        For each image the result with the lowest per-image mIoU is picked (ties: the first;
        an image with only ignored pixels contributes nothing either way); the picked
        per-image confusion matrices are summed into a dataset-level score. This is how
        robustness over a set of attacks is scored without re-running them.

        Raises:
            ConfigError: no results, or results over different numbers of images/classes.
        """
        if not results:
            raise ConfigError("Expected at least one EvalResult for worst_case, but got none")
        shapes = {tuple(r.per_image_confusion.shape) for r in results}
        if len(shapes) != 1:
            raise ConfigError(
                "Expected results over the same images and classes, but got shapes "
                f"{sorted(shapes)}"
            )
        stacked = torch.stack([r.per_image_confusion for r in results])  # [R, N, C, C]
        scores = torch.stack([per_image_miou(r.per_image_confusion) for r in results])  # [R, N]
        scores = torch.nan_to_num(scores, nan=math.inf)
        pick = scores.argmin(dim=0)  # [N]
        index = pick.view(1, -1, 1, 1).expand(1, *stacked.shape[1:])
        worst = stacked.gather(0, index)[0]
        first = results[0]
        return cls.from_confusion(
            worst,
            class_names=first.class_names,
            free_class=first.free_class,
            attack={"worst_case_of": [r.attack for r in results]},
            seconds=sum(r.seconds for r in results),
        )

    def to_dict(self) -> dict[str, Any]:
        """A JSON-friendly summary (no per-image matrices, no predictions)."""
        return {
            "miou": self.miou,
            "per_class_iou": dict(self.per_class_iou),
            "pixel_accuracy": self.pixel_accuracy,
            "obstacle_as_free": self.obstacle_as_free,
            "free_as_obstacle": self.free_as_obstacle,
            "per_image_miou": list(self.per_image_miou),
            "n_images": self.n_images,
            "seconds": self.seconds,
            "confusion": self.confusion.tolist(),
            "class_names": list(self.class_names),
            "free_class": self.free_class,
            "attack": self.attack,
        }
