"""One certification run on a dataset split: what ``robustseg certify`` writes and prints.

For the first ``num_images`` items, each image is certified alone (``sample_ids`` = its
index in the split, so its certificate is the one the bench computes for it) at every
radius. Under ``out``::

    summary.json             the settings, the certified scores per radius
                             (robustseg.certify.certified_scores) and per image
    panels/00000.png         with images: image | ground truth | smoothed prediction |
                             the certificate at each radius over the image (certified
                             free space green, certified obstacle red, abstained violet)
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from robustseg._atomic import atomic_write_json
from robustseg._modes import eval_mode
from robustseg.certify.base import ABSTAIN, Certifier
from robustseg.certify.metrics import certified_scores
from robustseg.certify.result import CertifiedResult
from robustseg.errors import ConfigError

__all__ = ["CertifyRun", "run_certify", "write_summary"]


class CertifyRun:
    """The certificates of a run, summed and per image.

    Attributes:
        radii: the radii certified at.
        confusion: ``[R, C, C + 1]`` certified counts summed over the images.
        smoothed: ``[C, C]`` the smoothed model's confusion summed over the images.
        per_image: one dict per image (index, abstain rate and certified pixel accuracy
            per radius, max radius).
        seconds: the time certification took.
    """

    def __init__(self, dataset: Any, certifier: Certifier, radii: Sequence[float]) -> None:
        self.dataset, self.certifier, self.radii = dataset, certifier, tuple(radii)
        classes = dataset.num_classes
        self.confusion = torch.zeros(len(self.radii), classes, classes + 1, dtype=torch.long)
        self.smoothed = torch.zeros(classes, classes, dtype=torch.long)
        self.per_image: list[dict[str, Any]] = []
        self.seconds = 0.0

    def add(self, index: int, result: CertifiedResult, label: torch.Tensor) -> None:
        """Count one image's certificate (``result`` of a batch of one)."""
        ignore = self.dataset.ignore_index
        counts = result.confusion(label[None], ignore)[:, 0]  # [R, C, C + 1]
        self.confusion += counts.cpu()
        self.smoothed += result.smoothed_confusion(label[None], ignore)[0].cpu()
        labelled = counts.sum(dim=(1, 2)).clamp_min(1)
        self.per_image.append(
            {
                "index": index,
                "abstain_rate": (counts[:, :, -1].sum(dim=1) / labelled).tolist(),
                "certified_pixel_accuracy": (
                    counts.diagonal(dim1=1, dim2=2).sum(dim=1) / labelled
                ).tolist(),
                "max_radius": result.max_radius,
            }
        )

    def scores(self) -> list[dict[str, Any]]:
        """The certified scores of every radius (:func:`certified_scores` as dicts)."""
        return [
            certified_scores(
                matrix,
                radius=radius,
                smoothed=self.smoothed,
                class_names=self.dataset.class_names,
                free_class=self.dataset.free_class,
            ).to_dict()
            for radius, matrix in zip(self.radii, self.confusion, strict=True)
        ]


def _panel(run: CertifyRun, image: torch.Tensor, label: torch.Tensor, result: Any) -> Any:
    from robustseg.visualize import certificate_overlay, image_to_uint8, mask_to_rgb, panel

    data, classes = run.dataset, run.dataset.num_classes
    free = data.free_class
    tiles = [
        image_to_uint8(image),
        mask_to_rgb(label, classes, data.ignore_index, free_class=free),
        mask_to_rgb(result.majority[0], classes, free_class=free),
    ]
    titles = ["image", "ground truth", "smoothed"]
    for radius, prediction in zip(run.radii, result.predictions, strict=True):
        overlay = certificate_overlay(image, prediction[0], classes, free_class=free)
        tiles.append(overlay)
        titles.append(f"R={radius:g}")
    params = run.certifier.params()
    what = "free green, obstacle red" if free is not None else "classes in their colours"
    caption = (
        f"certified ({what}), abstained violet: sigma {params.get('sigma')}, "
        f"n {params.get('n')}, alpha {params.get('alpha')}"
    )
    return panel(tiles, titles, caption)


def run_certify(
    model: torch.nn.Module,
    dataset: Any,
    certifier: Certifier,
    *,
    radii: Sequence[float],
    num_images: int,
    seed: int = 0,
    batch_size: int | None = None,
    max_memory: int | str | None = None,
    device: torch.device | str = "cpu",
    out: Path | None = None,
    images: bool = False,
) -> CertifyRun:
    """Certify the first ``num_images`` items of ``dataset`` (see the module), drawing each
    one's panel under ``out / "panels"`` when ``images``.

    Raises:
        ConfigError: an empty dataset or bad certifier arguments.
    """
    from robustseg.inspection.attack_run import _save_png

    count = min(num_images, len(dataset))
    if count < 1:
        raise ConfigError("Expected a dataset split with at least one image, but it has none")
    run = CertifyRun(dataset, certifier, radii)
    t0 = time.perf_counter()
    with eval_mode(model):
        for index in range(count):
            image, label = dataset[index]
            batch = image[None].float().to(device)
            result = certifier(
                model, batch, radius=list(radii), sample_ids=[index], seed=seed,
                batch_size=batch_size, max_memory=max_memory,
            )  # fmt: skip
            run.add(index, result, label.to(result.majority.device))
            if images and out is not None:
                drawn = _panel(run, image, label, result)
                _save_png(drawn, Path(out) / "panels" / f"{index:05d}.png")
    run.seconds = time.perf_counter() - t0
    return run


def write_summary(run: CertifyRun, out: Path, about: Mapping[str, Any]) -> Path:
    """Write ``out / "summary.json"`` atomically: ``about`` (model, dataset), the certifier,
    the radii, the scores per radius and per image."""
    document = {
        **about,
        "certifier": run.certifier.describe(),
        "radii": list(run.radii),
        "abstain_label": ABSTAIN,
        "num_images": len(run.per_image),
        "seconds": run.seconds,
        "scores": run.scores(),
        "per_image": run.per_image,
    }
    return atomic_write_json(Path(out) / "summary.json", document)
