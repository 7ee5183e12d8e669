"""What the report's gallery shows, captured when a cell is evaluated and cached with it.

The gallery of a trained (model, defense) is the few test images that an attack at the main
eps hurt most. The bench picks them from the cell's per-image confusion matrices as soon as
the cell is evaluated, keeps the clean and adversarial images and both predictions, and
writes them next to the cell (``RunDir.gallery``). The report only draws what is stored, so
a report of a finished grid never runs a model again.

A gallery can be captured for a cell cached earlier, so it carries its own digest rather
than one in the cell's record: the member ``content_sha256`` of the ``.npz`` is the SHA-256
of every other member's name, dtype, shape and bytes (:func:`gallery_verdict`). A gallery
that does not match it, or has none, is not used (one warning per file) and the bench
captures it again.
"""

from __future__ import annotations

import hashlib
import logging
import math
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from robustseg._atomic import atomic_write
from robustseg._digest import Verdict, once_per_version, warn_once
from robustseg.rundir.layout import RunDir

logger = logging.getLogger(__name__)

__all__ = [
    "GALLERY_SIZE",
    "MAIN_EPS_TARGET",
    "GalleryData",
    "gallery_verdict",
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


#: The member of a gallery file that holds the digest of the others.
_DIGEST = "content_sha256"


def _arrays_digest(arrays: Mapping[str, np.ndarray]) -> str:
    """The SHA-256 of ``arrays``: each one's name, dtype, shape and bytes, in name order."""
    digest = hashlib.sha256()
    for name in sorted(arrays):
        array = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}:{array.dtype.str}:{list(array.shape)};".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def save_gallery(root: Path, cell_hash: str, data: GalleryData) -> None:
    """Write ``data`` atomically as the gallery of cell ``cell_hash``, with its digest."""

    arrays: dict[str, np.ndarray] = {name: np.asarray(getattr(data, name)) for name in _ARRAYS}
    arrays["attack"] = np.array(data.attack)
    arrays["eps"] = np.array(data.eps, dtype=np.float64)
    arrays[_DIGEST] = np.array(_arrays_digest(arrays))

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            np.savez_compressed(handle, allow_pickle=False, **arrays)

    atomic_write(RunDir(root).gallery(cell_hash), write)


def _read(path: Path) -> tuple[dict[str, np.ndarray], Verdict]:
    """The arrays of a gallery file and whether they match its digest (an unreadable file:
    no arrays, a mismatch)."""
    try:
        with np.load(path, allow_pickle=False) as stored:
            arrays = {name: stored[name] for name in stored.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error):
        return {}, Verdict.MISMATCH
    recorded = arrays.pop(_DIGEST, None)
    if recorded is None:
        return arrays, Verdict.UNRECORDED
    intact = str(recorded) == _arrays_digest(arrays)
    return arrays, Verdict.INTACT if intact else Verdict.MISMATCH


def _warn(root: Path, path: Path, verdict: Verdict) -> None:
    where = path.relative_to(Path(root)).as_posix()
    message = (
        f"gallery {where} {verdict.describe()}, so it is not used (the bench captures it again)"
    )
    warn_once(logger, path, message)


def gallery_verdict(root: Path, cell_hash: str) -> Verdict | None:
    """Whether the gallery of cell ``cell_hash`` matches its digest (``None``: no gallery;
    computed once per version of the file). One that does not, or cannot be read, is
    warned about once."""
    path = RunDir(root).gallery(cell_hash)
    if not path.is_file():
        return None
    verdict = once_per_version(path, "gallery", lambda: _read(path)[1])
    if verdict is not Verdict.INTACT:
        _warn(root, path, verdict)
    return verdict


def load_gallery(root: Path, cell_hash: str) -> GalleryData | None:
    """The cached gallery of cell ``cell_hash``, or ``None`` when there is none, or it is
    unreadable or does not match its digest (warned about once, see :func:`gallery_verdict`)."""
    path = RunDir(root).gallery(cell_hash)
    if not path.is_file():
        return None
    arrays, verdict = _read(path)
    if verdict is not Verdict.INTACT:
        _warn(root, path, verdict)
        return None
    try:
        attack, eps = str(arrays["attack"]), float(arrays["eps"])
        stored = {name: arrays[name] for name in _ARRAYS}
    except (KeyError, ValueError, TypeError):
        return None
    if not math.isfinite(eps):
        return None
    return GalleryData(attack=attack, eps=eps, **stored)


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
