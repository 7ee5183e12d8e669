"""Attack the first images of a dataset and keep what the attack did, to look at it.

:func:`run_attack` evaluates the first ``num_images`` items clean and under the attack
(with :func:`~robustseg.engine.evaluate`, so the scores are the bench's scores) and keeps
the images, the adversarial images and both predictions. :meth:`AttackRun.write` puts
them under a folder::

    adversarial/00000.png    the adversarial image (8-bit PNG, so quantised to 1/255)
    perturbation/00000.png   the perturbation, amplified: 0.5 + delta / (2 max|delta|)
    panels/00000.png         image | ground truth | clean prediction | adversarial prediction,
                             with the per-image mIoU of both predictions
    summary.json             the attack, model, data, clean and adversarial scores
                             (dataset-level mIoU over these images, pixel accuracy, per-class
                             IoU, free-space safety rates) and per-image numbers

This is ``robustseg attack``.

Example:
    >>> from robustseg import ATTACKS, DATASETS
    >>> from robustseg.engine import build_model
    >>> from robustseg.inspection.attack_run import run_attack
    >>> data = DATASETS.create("synthetic-indoor", split="test", image_size=32, num_items=2)
    >>> model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    >>> run = run_attack(model, data, ATTACKS.create("fgsm", eps=0.03), num_images=2)
    >>> len(run.per_image), run.per_image[0]["linf"] <= 0.03 + 1e-6
    (2, True)
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from robustseg._atomic import atomic_write_bytes, atomic_write_json, make_dirs
from robustseg.engine import EvalResult, evaluate, resolve_device
from robustseg.errors import ConfigError
from robustseg.metrics import SegmentationScores, scores_from_confusion
from robustseg.validation import check_positive_int

__all__ = ["AttackRun", "run_attack"]

#: Ignored pixels are black in the panels.
_IGNORE_COLOUR = (0, 0, 0)


@dataclass
class AttackRun:
    """The first images of a dataset, clean and attacked.

    Attributes:
        attack: the attack's ``describe()``.
        clean: the clean evaluation of these images (with predictions).
        adversarial: their evaluation under the attack (predictions and adversarial images
            in ``inputs``).
        images: the clean images ``[N, 3, H, W]`` (CPU).
        masks: their labels ``[N, H, W]`` (CPU).
        per_image: per image: ``index``, ``clean_miou``, ``adversarial_miou``, ``linf`` and
            ``l2`` of the perturbation.
        seconds: wall time of both evaluations.
        device: where it ran.
        num_classes: the dataset's number of classes.
        ignore_index: the dataset's ignore index.
        title: the attack in a few words (``"pgd eps=0.01"``), for captions.
    """

    attack: dict[str, Any]
    clean: EvalResult
    adversarial: EvalResult
    images: torch.Tensor
    masks: torch.Tensor
    per_image: list[dict[str, Any]]
    seconds: float
    device: str
    num_classes: int
    ignore_index: int
    title: str

    def scores(self) -> tuple[SegmentationScores, SegmentationScores]:
        """The dataset-level ``(clean, adversarial)`` scores over these images."""
        return _scores(self.clean), _scores(self.adversarial)

    def summary(self, about: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """What ``summary.json`` holds: the attack, ``about`` (model, dataset), the scores.

        Args:
            about: further entries, e.g. ``{"model": ..., "dataset": ...}``.

        Returns:
            A JSON-ready mapping (NaN is written as ``null``).
        """
        clean, adversarial = self.scores()
        return {
            "attack": self.attack,
            **dict(about or {}),
            "num_images": len(self.per_image),
            "clean": clean.to_dict(),
            "adversarial": adversarial.to_dict(),
            "per_image": self.per_image,
            "seconds": self.seconds,
            "device": self.device,
        }

    def write(self, out: str | Path, about: Mapping[str, Any] | None = None) -> Path:
        """Write the adversarial images, perturbations, panels and ``summary.json``.

        Args:
            out: the folder (created).
            about: further ``summary.json`` entries (see :meth:`summary`).

        Returns:
            The path of ``summary.json``.
        """
        out = Path(out)
        for folder in ("adversarial", "perturbation", "panels"):
            make_dirs(out / folder)
        for i, row in enumerate(self.per_image):
            self._write_image(out, i, row)
        return atomic_write_json(out / "summary.json", self.summary(about))

    def _write_image(self, out: Path, i: int, row: Mapping[str, Any]) -> None:
        from robustseg.visualize import amplified_perturbation, image_to_uint8, panel

        adversarial = self.adversarial.inputs
        clean_pred, adv_pred = self.clean.predictions, self.adversarial.predictions
        if adversarial is None or clean_pred is None or adv_pred is None:
            raise ConfigError("Expected an AttackRun with its images, but it has none")
        name = f"{row['index']:05d}.png"
        _save_png(image_to_uint8(adversarial[i]), out / "adversarial" / name)
        _save_png(
            amplified_perturbation(self.images[i], adversarial[i])[0], out / "perturbation" / name
        )
        clean, adv = _fmt(row["clean_miou"]), _fmt(row["adversarial_miou"])
        tiles = [
            image_to_uint8(self.images[i]),
            self._mask(self.masks[i]),
            self._mask(clean_pred[i]),
            self._mask(adv_pred[i]),
        ]
        titles = ["image", "ground truth", f"clean mIoU {clean}", f"adversarial mIoU {adv}"]
        caption = (
            f"#{row['index']}  {self.title}"
            f"  clean mIoU {clean} -> adversarial {adv}  (max|delta| {row['linf']:.4f})"
        )
        _save_png(panel(tiles, titles, caption), out / "panels" / name)

    def _mask(self, mask: torch.Tensor) -> Any:
        from robustseg.visualize import mask_to_rgb

        free_class = self.clean.free_class
        return mask_to_rgb(
            mask,
            self.num_classes,
            self.ignore_index,
            free_class=free_class,
            ignore_colour=_IGNORE_COLOUR,
        )


def run_attack(
    model: nn.Module,
    dataset: Any,
    attack: Any,
    *,
    num_images: int = 8,
    batch_size: int = 4,
    device: str | torch.device = "auto",
    progress: bool = False,
    max_memory: int | str | None = None,
) -> AttackRun:
    """Evaluate the first ``num_images`` items of ``dataset`` clean and under ``attack``.

    Args:
        model, dataset, attack: a SegModel, a SegDataset of one image size, an attack.
        num_images: how many items from the start (fewer when the dataset is shorter).
        batch_size: images per batch.
        device: ``"auto"``, ``"cpu"``, ``"cuda"``, ...
        progress: show progress bars (only on a terminal).
        max_memory: device memory budget, bytes or text (``"4GiB"``): each batch runs as
            micro-batches that fit it, clean and attacked (scores unchanged); ``None``: none.

    Returns:
        The :class:`AttackRun`.

    Raises:
        ConfigError: a bad count or memory size, an empty dataset, or mixed image sizes.
    """
    check_positive_int(num_images, "num_images")
    dev = resolve_device(device)
    settings: dict[str, Any] = {
        "batch_size": batch_size,
        "device": dev,
        "progress": progress,
        "limit": num_images,
        "keep_predictions": True,
        "distributed": False,
        "max_memory": max_memory,
    }
    label = f"{getattr(attack, 'name', 'attack')} eps={getattr(attack, 'eps', 0):g}"
    clean = evaluate(model, dataset, description="clean", **settings)
    attacked = evaluate(
        model, dataset, attack=attack, description=label, keep_inputs=True, **settings
    )
    inputs = _attacked_inputs(clean, attacked)
    images, masks = _items(dataset, clean.n_images)
    return AttackRun(
        attack=attack.describe() if hasattr(attack, "describe") else {"name": label},
        clean=clean,
        adversarial=attacked,
        images=images,
        masks=masks,
        per_image=_per_image(clean, attacked, images, inputs),
        title=label,
        seconds=clean.seconds + attacked.seconds,
        device=str(dev),
        num_classes=len(clean.class_names),
        ignore_index=int(getattr(dataset, "ignore_index", 255)),
    )


def _attacked_inputs(clean: EvalResult, attacked: EvalResult) -> torch.Tensor:
    """The attacked images the evaluations kept; ConfigError when they could not (sizes
    differ)."""
    if attacked.inputs is None or clean.predictions is None:
        raise ConfigError(
            "Expected images of one size to attack, but the dataset's images differ in size",
            hint="resize them (dataset argument image_size)",
        )
    return attacked.inputs


def _items(dataset: Any, count: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The first ``count`` images and masks of ``dataset``, stacked."""
    items = [dataset[i] for i in range(count)]
    return torch.stack([image for image, _ in items]).float(), torch.stack([m for _, m in items])


def _per_image(
    clean: EvalResult, attacked: EvalResult, images: torch.Tensor, adversarial: torch.Tensor
) -> list[dict[str, Any]]:
    """Each image's mIoU clean and attacked, and the size of its perturbation."""
    delta = (adversarial - images).flatten(1)
    return [
        {
            "index": i,
            "clean_miou": clean.per_image_miou[i],
            "adversarial_miou": attacked.per_image_miou[i],
            "linf": float(delta[i].abs().max()),
            "l2": float(delta[i].norm(p=2)),
        }
        for i in range(clean.n_images)
    ]


def _scores(result: EvalResult) -> SegmentationScores:
    return scores_from_confusion(result.confusion, result.class_names, result.free_class)


def _fmt(value: float | None) -> str:
    if value is None or value != value:  # NaN: an image with only ignored pixels
        return "-"
    return f"{value:.3f}"


def _save_png(array: Any, path: Path) -> None:
    """Write a uint8 RGB array as PNG atomically (a clear error when the disk is full)."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    atomic_write_bytes(path, buffer.getvalue())
