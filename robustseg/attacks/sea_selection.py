"""Choosing, per image, which of several attack runs to count: per image or for the dataset."""

from __future__ import annotations

import torch
from torch import Tensor

from robustseg.errors import ConfigError
from robustseg.metrics import per_image_miou
from robustseg.validation import check_int

__all__ = ["dataset_level_worst", "per_image_worst"]


def _check_confusions(per_run_confusions: Tensor) -> Tensor:
    if not isinstance(per_run_confusions, Tensor) or per_run_confusions.ndim != 4:
        got = (
            list(per_run_confusions.shape)
            if isinstance(per_run_confusions, Tensor)
            else type(per_run_confusions).__name__
        )
        raise ConfigError(
            "Expected argument `per_run_confusions` to be a tensor [R, N, C, C] (runs, "
            f"images, classes, classes), but got {got}"
        )
    if per_run_confusions.shape[-1] != per_run_confusions.shape[-2]:
        raise ConfigError(
            "Expected square confusion matrices in `per_run_confusions`, but got "
            f"{list(per_run_confusions.shape[-2:])}"
        )
    return per_run_confusions.double()


def per_image_worst(per_run_confusions: Tensor) -> Tensor:
    """Per image, the run with the lowest per-image mIoU (the first of equals).

    Images without a labelled pixel (an undefined mIoU) take run 0.

    Args:
        per_run_confusions: ``[R, N, C, C]`` per-image confusion matrices of each run
            (rows true, columns predicted).

    Returns:
        ``[N]`` int64 run indices.

    Raises:
        ConfigError: not a ``[R, N, C, C]`` tensor.
    """
    scores = per_image_miou(_check_confusions(per_run_confusions))
    return torch.nan_to_num(scores, nan=torch.inf).argmin(dim=0)


def _miou(intersection: Tensor, union: Tensor) -> Tensor:
    """mIoU over the last dim from intersections and unions (classes with a union only)."""
    iou = torch.where(union > 0, intersection / union.clamp(min=1), torch.nan)
    return iou.nanmean(dim=-1)


def dataset_level_worst(per_run_confusions: Tensor, rounds: int = 3) -> Tensor:
    """Per image, the run to count so that the dataset's mIoU is lowest (a greedy choice).

    The dataset-level worst case of SEA (Croce, Singh & Hein, ECCV 2024): mIoU is computed
    from the confusion matrix summed over the images, so the per-image worst choice
    (:func:`per_image_worst`) does not minimise it. Starting from that choice, each round
    visits the images in order and gives each the run that lowers the dataset mIoU most
    given the other images' current runs (keeping its run unless one lowers it); it stops
    after ``rounds`` rounds or a round without a change. The dataset mIoU of the result
    is never above that of the per-image choice.

    Args:
        per_run_confusions: ``[R, N, C, C]`` per-image confusion matrices of each run.
        rounds: the most rounds (>= 0; 0 returns the per-image choice).

    Returns:
        ``[N]`` int64 run indices.

    Raises:
        ConfigError: not a ``[R, N, C, C]`` tensor, or ``rounds`` not an int >= 0.

    Example:
        >>> import torch
        >>> runs = torch.tensor([[[[5, 0], [0, 5]]], [[[0, 5], [5, 0]]]])  # R=2, N=1
        >>> dataset_level_worst(runs).tolist()
        [1]
    """
    rounds = check_int("rounds", rounds, minimum=0)
    matrices = _check_confusions(per_run_confusions)
    intersection = matrices.diagonal(dim1=-2, dim2=-1)  # [R, N, C]
    union = matrices.sum(dim=-1) + matrices.sum(dim=-2) - intersection
    chosen = per_image_worst(per_run_confusions)
    images = torch.arange(matrices.shape[1])
    total_i, total_u = intersection[chosen, images].sum(0), union[chosen, images].sum(0)
    for _ in range(rounds):
        changed = False
        for n in range(matrices.shape[1]):
            current = int(chosen[n])
            cand_i = total_i - intersection[current, n] + intersection[:, n]  # [R, C]
            cand_u = total_u - union[current, n] + union[:, n]
            scores = torch.nan_to_num(_miou(cand_i, cand_u), nan=torch.inf)
            best = int(scores.argmin())
            if scores[best] < scores[current] - 1e-12:
                chosen[n] = best
                total_i, total_u = cand_i[best], cand_u[best]
                changed = True
        if not changed:
            break
    return chosen
