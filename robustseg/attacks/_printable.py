"""Printability of a patch: the printable colour range, non-printability score, total variation.

A printer cannot reproduce every RGB value: saturated extremes come out duller. robustseg
models this with a per-channel printable range :data:`PRINTABLE_RANGE` (the patch is kept
inside it when ``printable=True``) and a small palette of printable colours
:data:`PALETTE` for the non-printability score of Sharif et al. (CCS 2016), taken, as in
Thys et al. (CVPR-W 2019), as the mean over pixels of the distance to the nearest
palette colour. Total variation (the mean absolute difference of neighbouring pixels)
keeps the patch smooth, so that printing and the camera's blur change it little.
"""

from __future__ import annotations

import itertools

import torch
from torch import Tensor

__all__ = ["PALETTE", "PRINTABLE_RANGE", "non_printability", "total_variation"]

#: The per-channel range of colours a common printer reproduces (pixel space [0, 1]).
PRINTABLE_RANGE = (0.1, 0.9)

_LEVELS = (0.15, 0.5, 0.85)
#: Printable colours ``[27, 3]``: every combination of three levels per channel.
PALETTE = torch.tensor(list(itertools.product(_LEVELS, repeat=3)))


def non_printability(patch: Tensor) -> Tensor:
    """The non-printability score of ``patch`` ``[3, h, w]``: mean distance to the palette.

    Returns:
        A scalar tensor, 0 when every pixel is a palette colour.
    """
    palette = PALETTE.to(device=patch.device, dtype=patch.dtype)
    pixels = patch.flatten(1).T  # [h * w, 3]
    distance = (pixels[:, None, :] - palette[None]).pow(2).sum(dim=-1).add(1e-12).sqrt()
    return distance.min(dim=1).values.mean()


def total_variation(patch: Tensor) -> Tensor:
    """The mean absolute difference between neighbouring pixels of ``patch`` ``[3, h, w]``."""
    dx = (patch[:, :, 1:] - patch[:, :, :-1]).abs().mean()
    dy = (patch[:, 1:, :] - patch[:, :-1, :]).abs().mean()
    return dx + dy
