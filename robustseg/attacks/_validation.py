"""Input checks of the attacks (tensors); argument checks live in :mod:`robustseg.validation`."""

from __future__ import annotations

from typing import Any

import torch

from robustseg.errors import ConfigError
from robustseg.validation import (  # noqa: F401  (re-exported while callers move)
    NORMS,
    check_bool,
    check_eps,
    check_int,
    check_norm,
    check_positive_float,
)


def check_labels(labels: Any, images: torch.Tensor, *, name: str = "labels") -> torch.Tensor:
    """``labels`` as an int64 tensor ``[B, H, W]`` matching ``images`` ``[B, 3, H, W]``.

    Raises:
        ConfigError: not a tensor, not integer, a batch size or spatial size mismatch.
    """
    if not isinstance(labels, torch.Tensor):
        raise ConfigError(
            f"Expected `{name}` to be a torch.Tensor, but got {type(labels).__name__}"
        )
    if labels.is_floating_point() or labels.is_complex() or labels.dtype == torch.bool:
        raise ConfigError(
            f"Expected `{name}` to be an integer class-index tensor, but got dtype {labels.dtype}"
        )
    batch, _, height, width = images.shape
    if labels.ndim != 3:
        raise ConfigError(
            f"Expected `{name}` of shape [B, H, W] = {[batch, height, width]}, "
            f"but got {list(labels.shape)}"
        )
    if labels.shape[0] != batch:
        raise ConfigError(
            f"Expected `{name}` with batch size {batch} (as `images`), but got {labels.shape[0]}"
        )
    if tuple(labels.shape[1:]) != (height, width):
        raise ConfigError(
            f"Expected `{name}` of spatial size {[height, width]} (as `images`), "
            f"but got {list(labels.shape[1:])}"
        )
    return labels.to(device=images.device, dtype=torch.long)


def check_sample_ids(sample_ids: Any, batch: int) -> list[int] | None:
    """``sample_ids`` as a list of ``batch`` ints, or ``None``.

    Raises:
        ConfigError: wrong type or length.
    """
    if sample_ids is None:
        return None
    if isinstance(sample_ids, torch.Tensor):
        if sample_ids.is_floating_point() or sample_ids.ndim != 1:
            raise ConfigError(
                "Expected `sample_ids` to be a 1-d integer tensor, but got "
                f"shape {list(sample_ids.shape)} and dtype {sample_ids.dtype}"
            )
        ids = [int(v) for v in sample_ids.tolist()]
    else:
        try:
            ids = list(sample_ids)
        except TypeError:
            raise ConfigError(
                f"Expected `sample_ids` to be a sequence of ints, but got {sample_ids!r}"
            ) from None
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in ids):
            raise ConfigError(f"Expected `sample_ids` to be ints, but got {ids!r}")
    if len(ids) != batch:
        raise ConfigError(
            f"Expected `sample_ids` with one id per image ({batch}), but got {len(ids)}"
        )
    return ids
