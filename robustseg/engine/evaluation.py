"""Evaluation, clean or under an attack: :func:`evaluate` and :class:`EvalResult`."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn
from torch.utils.data import Dataset

from robustseg.engine import distributed as _dist
from robustseg.engine._progress import ProgressBar
from robustseg.engine._runtime import autocast, eval_mode, make_loader, resolve_device
from robustseg.errors import AttackError, ConfigError, NumericalError
from robustseg.metrics import per_image_confusion, per_image_miou, scores_from_confusion

__all__ = ["EvalResult", "evaluate"]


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
    ) -> EvalResult:
        """Build a result from per-image confusion matrices ``[N, C, C]``."""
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


def _span(index: torch.Tensor) -> str:
    ids = index.tolist()
    return f"{ids[0]}..{ids[-1]}" if len(ids) > 1 else str(ids[0])


def _check_finite(logits: torch.Tensor, label: str, index: torch.Tensor, amp: bool) -> None:
    """Raise instead of scoring the argmax of NaN/inf logits (a meaningless mIoU)."""
    finite = torch.isfinite(logits.detach())
    if bool(finite.all()):
        return
    bad = (~finite).flatten(1).any(dim=1)
    images = [int(i) for i, b in zip(index.tolist(), bad.tolist(), strict=True) if b]
    kind = "NaN" if bool(torch.isnan(logits).any()) else "infinite"
    raise NumericalError(
        f"{label}: the model outputs {kind} logits for dataset images {images[:10]}"
        + (f" (and {len(images) - 10} more)" if len(images) > 10 else "")
        + "; its mIoU would be meaningless",
        hint="evaluate without --amp (float16 can overflow)"
        if amp
        else "check the checkpoint's weights (a diverged training run?) and the inputs",
    )


def evaluate(
    model: nn.Module,
    dataset: Dataset[Any],
    *,
    attack: Any = None,
    batch_size: int = 8,
    device: str | torch.device = "auto",
    progress: bool = False,
    num_workers: int = 0,
    amp: bool = False,
    keep_predictions: bool = False,
    description: str | None = None,
    distributed: bool | None = None,
) -> EvalResult:
    """Evaluate ``model`` on ``dataset``, clean or under ``attack``.

    The model runs in eval mode (its modes are restored afterwards) and is moved to
    ``device``. The attack gets the dataset indices as ``sample_ids``, so each image's random
    start depends only on the attack's seed and the image, not on the batch it lands in:
    sharded or re-batched evaluations give the same adversarial images.

    Under ``torch.distributed`` (``torchrun``, see :mod:`robustseg.engine.distributed`) every
    rank must call this: each rank attacks and scores a contiguous run of the batches a
    single process would run, and the per-image confusion matrices are gathered back into
    dataset order on every rank, so the result (mIoU, per-image scores) is exactly the
    single-process one.

    Args:
        model: a SegModel (images in [0, 1] -> logits ``[B, C, H, W]``).
        dataset: a SegDataset (``num_classes``, ``class_names``, ``ignore_index``,
            ``free_class``); items ``(image, mask)``.
        attack: an attack object (``attack(model, images, labels, sample_ids=...)``), or
            ``None`` for clean images.
        batch_size: images per batch.
        device: ``"auto"``, ``"cpu"``, ``"cuda"``, ...
        progress: show a progress bar (only on a terminal).
        num_workers: DataLoader workers.
        amp: mixed-precision forward passes (the attack runs inside autocast too).
        keep_predictions: keep the predicted labels in the result.
        description: text for the progress bar.
        distributed: shard over the ranks of the process group; ``None`` (default) does when
            a group of more than one process is initialised, ``False`` evaluates the whole
            dataset in this process alone.

    Returns:
        The :class:`EvalResult`.

    Raises:
        ConfigError: a dataset without classes, an empty dataset, or a bad batch size.
        NumericalError: the model outputs NaN or infinite logits (naming the images).
        AttackError: the attack cannot run meaningfully (NaN or constant logits).
    """
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ConfigError(
            f"Expected argument `batch_size` to be an int >= 1, but got {batch_size!r}"
        )
    class_names = tuple(getattr(dataset, "class_names", ()) or ())
    num_classes = getattr(dataset, "num_classes", len(class_names)) or getattr(
        model, "num_classes", 0
    )
    if not num_classes:
        raise ConfigError("Expected a dataset with `num_classes` (a SegDataset)")
    if not class_names:
        class_names = tuple(str(i) for i in range(num_classes))
    ignore_index = int(getattr(dataset, "ignore_index", 255))
    free_class = getattr(dataset, "free_class", None)
    if len(dataset) == 0:  # type: ignore[arg-type]
        raise ConfigError("Expected a non-empty dataset to evaluate, but it has no items")
    if distributed is None:
        _dist.init()
        distributed = _dist.is_distributed()
    sharded = bool(distributed) and _dist.is_distributed()
    dev = resolve_device(device)
    if sharded:
        dev = _dist.resolve_device(dev)
        progress = progress and _dist.is_main()
    model.to(dev)
    loader = make_loader(
        dataset,
        batch_size=batch_size,
        shuffle=False,
        seed=0,
        num_workers=num_workers,
        drop_last=False,
        pin_memory=dev.type == "cuda",
        batch_sampler=_dist.shard_batches(
            len(dataset),  # type: ignore[arg-type]
            batch_size,
            rank=_dist.rank(),
            world=_dist.world_size(),
        )
        if sharded
        else None,
    )
    matrices: list[torch.Tensor] = []
    predictions: list[torch.Tensor] = []
    label = description or ("clean" if attack is None else f"attack {getattr(attack, 'name', '')}")
    start = time.perf_counter()
    with eval_mode(model), ProgressBar(label, len(loader), enabled=progress) as bar:
        for images, masks, index in loader:
            images = images.to(dev, non_blocking=True)
            masks = masks.to(dev, non_blocking=True)
            with autocast(dev, amp):
                if attack is not None:
                    try:
                        images = attack(model, images, masks, sample_ids=index.tolist())
                    except AttackError as exc:
                        raise AttackError(
                            f"{label}: {exc.message} (dataset images {_span(index)})",
                            hint=exc.hint,
                        ) from exc
                with torch.no_grad():
                    logits = model(images)
            _check_finite(logits, label, index, amp)
            pred = logits.argmax(dim=1)
            matrices.append(per_image_confusion(pred, masks, num_classes, ignore_index).cpu())
            if keep_predictions:
                dtype = torch.uint8 if num_classes <= 256 else torch.int64
                predictions.append(pred.to("cpu", dtype))
            bar.advance(1)
    local = (
        torch.cat(matrices)
        if matrices
        else torch.zeros((0, num_classes, num_classes), dtype=torch.int64)
    )
    if sharded:
        local = _dist.gather_rows(local.to(dev)).cpu()
        if keep_predictions:
            shards: list[Any] = [None] * _dist.world_size()
            torch.distributed.all_gather_object(shards, predictions)
            predictions = [p for shard in shards for p in shard]
    seconds = time.perf_counter() - start
    kept = None
    if keep_predictions and predictions:
        shapes = {p.shape[1:] for p in predictions}
        kept = torch.cat(predictions) if len(shapes) == 1 else None
    return EvalResult.from_confusion(
        local,
        class_names=class_names,
        free_class=free_class,
        attack=attack.describe() if attack is not None and hasattr(attack, "describe") else None,
        seconds=seconds,
        predictions=kept,
    )
