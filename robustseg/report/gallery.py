"""The report's gallery: the worst-hit test images of each trained model, from the cache.

Per trained (model, defense), the gallery is what the bench stored with the cell of the
first attack at the main eps (:mod:`robustseg.rundir.gallery`): the clean image, the
adversarial image, the amplified perturbation, the ground truth and both predictions, worst
first. The report only draws what is stored; it never runs a model. A cell without a stored
gallery (an older cache, a merged result) gets a note instead of images.
"""

from __future__ import annotations

import base64
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from robustseg.rundir.gallery import GalleryData, load_gallery, main_eps
from robustseg.rundir.records import CellResult
from robustseg.rundir.results import BenchResults
from robustseg.visualize import (
    IGNORE_GREY,
    amplified_perturbation,
    class_palette,
    image_to_uint8,
    mask_to_rgb,
)

__all__ = ["COLUMNS", "DefenseGallery", "GalleryRow", "GallerySection", "Panel", "build_gallery"]

#: The image columns of a gallery row, in order.
COLUMNS = (
    "clean image",
    "adversarial image",
    "perturbation (amplified)",
    "ground truth",
    "clean prediction",
    "adversarial prediction",
)


@dataclass
class Panel:
    """One image of a gallery row: a PNG ``data:`` URI, its alt text and a short caption."""

    uri: str
    alt: str
    caption: str = ""


@dataclass
class GalleryRow:
    """One test image: its panels (:data:`COLUMNS`) and its per-image mIoU as evaluated."""

    index: int
    panels: list[Panel]
    clean_miou: float
    adv_miou: float

    @property
    def drop(self) -> float:
        """Clean minus adversarial per-image mIoU."""
        return self.clean_miou - self.adv_miou


@dataclass
class DefenseGallery:
    """The worst-hit images of one trained (model, defense), or notes saying why there are none."""

    model: str
    defense: str
    rows: list[GalleryRow] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


@dataclass
class GallerySection:
    """Everything the gallery section shows.

    Attributes:
        attack: the attack of the gallery (the first of the config), ``None`` without one.
        eps: the main eps, ``None`` when no eps > 0 was evaluated.
        galleries: one per (model, defense), config order.
        legend: ``[(class name, "#rrggbb"), ...]`` of the mask colours, ignored pixels last.
        note: why the section is empty, if it is.
    """

    attack: str | None
    eps: float | None
    galleries: list[DefenseGallery] = field(default_factory=list)
    legend: list[tuple[str, str]] = field(default_factory=list)
    note: str | None = None


def png_data_uri(array: np.ndarray) -> str:
    """``data:image/png;base64,...`` of an ``[H, W, 3]`` (or ``[H, W]``) uint8 array."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(array)).save(buffer, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def legend(class_names: list[str], free_class: int | None) -> list[tuple[str, str]]:
    """``[(label, "#rrggbb"), ...]`` of the mask colours, ignored pixels last."""
    colours = [*class_palette(len(class_names), free_class), IGNORE_GREY]
    names = [*class_names, "ignored / unlabelled"]
    return [
        (name, "#{:02x}{:02x}{:02x}".format(*colour))
        for name, colour in zip(names, colours, strict=True)
    ]


def _rows(data: GalleryData, cell: CellResult, size: int) -> list[GalleryRow]:
    classes = len(cell.per_class_iou)  # the masks are drawn in the default palette

    def mask(values: Any) -> str:
        return png_data_uri(mask_to_rgb(values, classes))

    rows = []
    for k in range(min(size, len(data))):
        index = int(data.indices[k])
        delta, factor = amplified_perturbation(data.images[k], data.adv_images[k])
        what = f"test image #{index}"
        under = f"under {data.attack} at eps {data.eps:g}"
        panels = [
            Panel(png_data_uri(image_to_uint8(data.images[k])), f"{what}, clean"),
            Panel(png_data_uri(image_to_uint8(data.adv_images[k])), f"{what}, {under}"),
            Panel(
                png_data_uri(delta),
                f"perturbation of {what}, amplified {factor:.0f} times",
                f"×{factor:.0f}",
            ),
            Panel(mask(data.labels[k]), f"ground truth of {what}"),
            Panel(mask(data.clean_pred[k]), f"clean prediction on {what}"),
            Panel(mask(data.adv_pred[k]), f"prediction on {what} {under}"),
        ]
        rows.append(GalleryRow(index, panels, float(data.clean_miou[k]), float(data.adv_miou[k])))
    return rows


def _defense_gallery(
    out: Path, results: BenchResults, model: str, defense: str, attack: str, eps: float, size: int
) -> tuple[DefenseGallery, list[tuple[str, str]]]:
    gallery = DefenseGallery(model, defense)
    trained = any((t.model, t.defense) == (model, defense) for t in results.trainings)
    cell = results.cell(model, defense, attack, eps)
    if not trained:
        gallery.notes.append("not trained yet (missing training)")
    elif cell is None:
        gallery.notes.append(f"the cell {attack} at eps {eps:g} is not evaluated yet")
    elif (data := load_gallery(out, cell.cell_hash)) is None:
        gallery.notes.append(
            "no gallery is cached with this cell (a cache of an older robustseg, or a merged "
            "result); the report never recomputes one"
        )
    else:
        try:
            gallery.rows = _rows(data, cell, size)
        except (ValueError, IndexError, TypeError) as exc:
            gallery.notes.append(f"the cached gallery of cell {cell.cell_hash} is unusable: {exc}")
            return gallery, []
        return gallery, legend(list(cell.per_class_iou), None)
    return gallery, []


def build_gallery(out: Path, results: BenchResults, *, size: int) -> GallerySection:
    """The gallery section of the bench directory ``out``, drawn from its cache only.

    Args:
        out: the bench output directory (its cells' galleries, ``RunDir.gallery``).
        results: its results.
        size: at most this many images per (model, defense); 0 turns the gallery off.

    Returns:
        The section; missing trainings, cells or cached galleries give notes, not errors.
    """
    attacks = results.config.get("attacks") or []
    attack = str(attacks[0].get("label") or attacks[0]["name"]) if attacks else None
    eps = main_eps(results.eps)
    if size == 0:
        return GallerySection(attack, eps, note="The gallery was turned off.")
    if attack is None or eps is None:
        return GallerySection(attack, eps, note="No eps > 0 was evaluated: there is no gallery.")
    section = GallerySection(attack, eps)
    for model in results.models:
        for defense in results.defenses:
            gallery, colours = _defense_gallery(out, results, model, defense, attack, eps, size)
            section.galleries.append(gallery)
            section.legend = section.legend or colours
    return section
