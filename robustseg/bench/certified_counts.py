"""What a ``certified`` bench cell caches, and the certified counts of any radius from it.

SegCertify decides a pixel from its sample count ``k`` alone (its p-value
``P[Bin(n, tau) >= k]`` falls as ``k`` grows), and the multiple-testing correction of an
image needs only how many of its pixels have each ``k``. So a certified cell caches, per
image, how many pixels have each (label, majority class, count) — rows
``(image, label, majority, k, pixels)`` (int64 ``[M, 5]``; ``label`` is ``C`` for a pixel
labelled ``ignore_index``, which still is one test of its image's family), written by
:func:`count_rows` — and the certified counts ``[R, N, C, C + 1]`` of *any* radius, and the
smoothed model's confusion matrices ``[N, C, C]``, are recomputed from them when results
are assembled (:func:`certified_counts`), with the very tests and corrections of
:mod:`robustseg.certify.stats`. A new radius therefore needs no new samples and no new
cell key; ``sigma``, ``n0``, ``n``, ``alpha``, ``correction`` and the seed do (they are in
the cell's key through the certifier's ``describe()``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from robustseg.certify import stats
from robustseg.errors import ConfigError
from robustseg.validation import unknown_choice

__all__ = ["ROW_FIELDS", "certified_counts", "count_rows"]

#: The columns of a certified cell's rows.
ROW_FIELDS = ("image", "label", "majority", "k", "pixels")


def count_rows(
    majority: torch.Tensor,
    counts: torch.Tensor,
    labels: torch.Tensor,
    positions: Sequence[int],
    *,
    num_classes: int,
    n: int,
    ignore_index: int = 255,
) -> np.ndarray:
    """The rows ``(image, label, majority, k, pixels)`` of a batch's certificates.

    Args:
        majority: ``[B, H, W]`` the class each pixel's test is about
            (:attr:`~robustseg.certify.CertifiedResult.majority`).
        counts: ``[B, H, W]`` its count ``k`` among the ``n`` estimation samples.
        labels: ``[B, H, W]`` labels in ``0 .. C - 1`` or ``ignore_index``.
        positions: each image's index in the test split.
        num_classes: ``C``.
        n: the estimation samples.
        ignore_index: the label value of unlabelled pixels.

    Returns:
        int64 ``[M, 5]``, sorted by image, label, majority and ``k``.

    Raises:
        ConfigError: labels outside the classes.
    """
    classes, levels = int(num_classes), int(n) + 1
    labels = labels.to(majority.device).long()
    valid = labels != ignore_index
    if bool((valid & ((labels < 0) | (labels >= classes))).any()):
        raise ConfigError(f"Expected label values in [0, {classes}) or {ignore_index}")
    label = torch.where(valid, labels, classes)
    image = torch.as_tensor(list(positions), dtype=torch.long, device=majority.device)
    image = image.view(-1, 1, 1).expand_as(label)
    key = ((image * (classes + 1) + label) * classes + majority.long()) * levels + counts.long()
    unique, pixels = torch.unique(key.reshape(-1), return_counts=True)
    k, rest = unique % levels, unique // levels
    major, rest = rest % classes, rest // classes
    rows = torch.stack([rest // (classes + 1), rest % (classes + 1), major, k, pixels], dim=1)
    return rows.cpu().numpy().astype(np.int64)


def _check_rows(rows: np.ndarray, num_images: int, num_classes: int, n: int) -> torch.Tensor:
    table = torch.as_tensor(np.asarray(rows), dtype=torch.long)
    bounds = (num_images, num_classes + 1, num_classes, n + 1)
    if (
        table.ndim != 2
        or table.shape[1] != len(ROW_FIELDS)
        or not all(
            bool(((table[:, i] >= 0) & (table[:, i] < b)).all()) for i, b in enumerate(bounds)
        )
    ):
        raise ConfigError(
            f"Expected certified rows {list(ROW_FIELDS)} of {num_images} images, {num_classes} "
            f"classes and n={n}, but got an array of shape {list(table.shape)} out of range",
            hint="the cell is damaged: delete it from cache/cells to certify it again",
        )
    return table


def _rejected(per_k: torch.Tensor, n: int, z: float, alpha: float, correction: str) -> torch.Tensor:
    """Bool ``[N, n + 1]``: whether a pixel of image ``i`` with count ``k`` is certified.

    The same decisions as ``stats.correct(stats.binomial_pvalues(k, n, z), alpha,
    correction)`` on the image's pixels: Holm tests pixels from the largest ``k`` (smallest
    p-value) down, ``p <= alpha / (m - i)`` with ``i`` the pixels before; pixels of one
    ``k`` share a p-value, so the first of them decides for all.
    """
    pvalues = stats.binomial_tail_table(n, z).exp()  # [n + 1], as binomial_pvalues
    total = per_k.sum(dim=1, keepdim=True)  # m per image
    if correction == "bonferroni":
        return (pvalues <= alpha / total.double()).expand_as(per_k)
    if correction != "holm":
        raise unknown_choice("correction", correction, list(stats.CORRECTIONS))
    down = per_k.flip(1)  # k = n, n - 1, ..., 0
    before = down.cumsum(dim=1) - down
    passed = pvalues.flip(0) <= alpha / (total - before).double()
    passed |= down == 0  # a count no pixel has tests nothing
    return passed.to(torch.uint8).cummin(dim=1).values.bool().flip(1)


def certified_counts(
    rows: np.ndarray,
    *,
    num_images: int,
    num_classes: int,
    n: int,
    sigma: float,
    alpha: float,
    correction: str,
    radii: Sequence[float],
) -> tuple[torch.Tensor, torch.Tensor]:
    """The certified counts of a cell's rows at each radius, and the smoothed confusion.

    Returns:
        ``(certified [R, N, C, C + 1], smoothed [N, C, C])``, int64: as
        :meth:`~robustseg.certify.CertifiedResult.confusion` and
        :meth:`~robustseg.certify.CertifiedResult.smoothed_confusion` of the certificates.

    Raises:
        ConfigError: rows out of range for the cell.
    """
    table = _check_rows(rows, num_images, num_classes, n)
    image, label, major, k, pixels = table.unbind(dim=1)
    per_k = torch.zeros(num_images, n + 1, dtype=torch.long)
    per_k.index_put_((image, k), pixels, accumulate=True)
    valid = label < num_classes
    image, label, major, k, pixels = (t[valid] for t in (image, label, major, k, pixels))
    wide = num_classes + 1
    smoothed = torch.zeros(num_images * num_classes * num_classes, dtype=torch.long)
    smoothed.index_add_(0, (image * num_classes + label) * num_classes + major, pixels)
    out = []
    for radius in radii:
        certified = _rejected(per_k, n, float(radius) / sigma, alpha, correction)[image, k]
        column = torch.where(certified, major, num_classes)
        counts = torch.zeros(num_images * num_classes * wide, dtype=torch.long)
        counts.index_add_(0, (image * num_classes + label) * wide + column, pixels)
        out.append(counts.view(num_images, num_classes, wide))
    empty = torch.zeros(0, num_images, num_classes, wide, dtype=torch.long)
    certified_all = torch.stack(out) if out else empty
    return certified_all, smoothed.view(num_images, num_classes, num_classes)
