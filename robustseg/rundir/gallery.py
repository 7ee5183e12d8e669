"""What the report's gallery shows, captured when a cell is evaluated and cached with it.

The gallery of a trained (model, defense) is the few test images that an attack at the main
eps hurt most. The bench picks them from the cell's per-image confusion matrices as soon as
the cell is evaluated, keeps the clean and adversarial images and both predictions, and
writes them next to the cell (``RunDir.gallery``). The report only draws what is stored, so
a report of a finished grid never runs a model again.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from robustseg._atomic import atomic_write
from robustseg.rundir.layout import RunDir

__all__ = [
    "GALLERY_SIZE",
    "MAIN_EPS_TARGET",
    "GalleryData",
    "load_gallery",
    "main_eps",
    "save_gallery",
    "select_worst",
]

#: The gallery's eps is the one closest to this among the grid's eps > 0.
MAIN_EPS_TARGET = 0.01
#: How many images a gallery keeps.
GALLERY_SIZE = 4


@dataclass
class GalleryData:
    """The worst-hit test images of one attacked cell, worst first.

    Attributes:
        attack: the attack's display name.
        eps: its eps.
        indices: ``[k]`` test-set indices.
        images: ``[k, 3, H, W]`` float32 clean images in [0, 1].
        adv_images: ``[k, 3, H, W]`` float32 adversarial images in [0, 1].
        labels: ``[k, H, W]`` int64 ground truth (``ignore_index`` where unlabelled).
        clean_pred: ``[k, H, W]`` int64 predictions on the clean images.
        adv_pred: ``[k, H, W]`` int64 predictions on the adversarial images.
        clean_miou: ``[k]`` float64 per-image mIoU of the clean cell (as cached).
        adv_miou: ``[k]`` float64 per-image mIoU of the attacked cell (as cached).
    """

    attack: str
    eps: float
    indices: np.ndarray
    images: np.ndarray
    adv_images: np.ndarray
    labels: np.ndarray
    clean_pred: np.ndarray
    adv_pred: np.ndarray
    clean_miou: np.ndarray
    adv_miou: np.ndarray

    def __len__(self) -> int:
        return int(self.indices.shape[0])


_ARRAYS = tuple(f.name for f in fields(GalleryData) if f.name not in ("attack", "eps"))


def main_eps(eps: Sequence[float]) -> float | None:
    """The gallery's eps: the one closest to ``MAIN_EPS_TARGET`` among eps > 0, or ``None``."""
    positive = [e for e in eps if e > 0]
    if not positive:
        return None
    return min(positive, key=lambda e: (abs(e - MAIN_EPS_TARGET), e))


def save_gallery(root: Path, cell_hash: str, data: GalleryData) -> None:
    """Write ``data`` atomically as the gallery of cell ``cell_hash``."""

    arrays: dict[str, np.ndarray] = {name: np.asarray(getattr(data, name)) for name in _ARRAYS}
    arrays["attack"] = np.array(data.attack)
    arrays["eps"] = np.array(data.eps, dtype=np.float64)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            np.savez_compressed(handle, allow_pickle=False, **arrays)

    atomic_write(RunDir(root).gallery(cell_hash), write)


def load_gallery(root: Path, cell_hash: str) -> GalleryData | None:
    """The cached gallery of cell ``cell_hash``, or ``None`` when there is none (or unreadable)."""
    path = RunDir(root).gallery(cell_hash)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as stored:
            arrays = {name: stored[name] for name in _ARRAYS}
            attack, eps = str(stored["attack"]), float(stored["eps"])
    except (OSError, KeyError, ValueError):
        return None
    if not math.isfinite(eps):
        return None
    return GalleryData(attack=attack, eps=eps, **arrays)


def _per_image_miou(matrices: np.ndarray) -> np.ndarray:
    import torch

    from robustseg.metrics import per_image_miou

    return per_image_miou(torch.from_numpy(np.asarray(matrices))).numpy().astype(np.float64)


def select_worst(
    clean: np.ndarray, adversarial: np.ndarray, size: int = GALLERY_SIZE
) -> list[tuple[int, float, float]]:
    """The ``size`` images with the largest drop of per-image mIoU, worst first.

    Args:
        clean: per-image confusion matrices ``[N, C, C]`` of the clean evaluation.
        adversarial: those of the attacked evaluation, same images.
        size: how many to return.

    Returns:
        ``[(dataset index, clean mIoU, adversarial mIoU), ...]``; images with an undefined
        score (only ignored pixels) are left out; ties keep dataset order.

    Example:
        >>> eye = np.array([[[2, 0], [0, 2]]] * 3)
        >>> bad = eye.copy(); bad[1] = [[0, 2], [2, 0]]
        >>> [i for i, _, _ in select_worst(eye, bad, 2)]
        [1, 0]
    """
    clean_scores = _per_image_miou(clean)
    adv_scores = _per_image_miou(adversarial)
    drop = clean_scores - adv_scores
    order = sorted(
        (i for i in range(len(drop)) if math.isfinite(drop[i])), key=lambda i: (-drop[i], i)
    )
    return [(i, float(clean_scores[i]), float(adv_scores[i])) for i in order[:size]]
