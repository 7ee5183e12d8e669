"""Checks of the tensors an attack is called with: images, labels, sample ids.

Public and stable, for attack and defense plugins that take the same inputs; argument
checks (``eps``, ``steps`` ...) are in :mod:`robustseg.validation`. Every check raises
:class:`~robustseg.errors.ConfigError` naming the argument and what is wrong.
"""

from __future__ import annotations

from typing import Any

import torch

from robustseg.errors import ConfigError
from robustseg.models.base import check_images

__all__ = ["ATTACK_DTYPES", "check_attack_images", "check_labels", "check_sample_ids"]

#: The image dtypes an attack accepts: its arithmetic runs in the images' dtype.
ATTACK_DTYPES = (torch.float32, torch.float64)


def check_attack_images(images: Any) -> torch.Tensor:
    """``images`` as an attack input: a float32 or float64 batch ``[B, 3, H, W]`` in [0, 1].

    The attack's steps and its projection onto the eps ball run in the images' dtype
    (the model still sees its own dtype). Half precision is refused: float16 and
    bfloat16 are too coarse for the ball (near 1 their spacing is 2^-11 and 2^-8, a
    large part of an eps of 0.01), so rounding the result would leave it.

    Raises:
        ConfigError: not an image batch in [0, 1] (see
            :func:`~robustseg.models.base.check_images`), or a dtype other than float32
            and float64, naming it.
    """
    check_images(images)
    if images.dtype not in ATTACK_DTYPES:
        raise ConfigError(
            f"Expected `images` of dtype torch.float32 or torch.float64 for an attack, "
            f"but got {images.dtype}",
            hint="the eps ball is defined in float32 pixel space and half precision cannot "
            "hold it; attack images.float() and cast the result if you need to",
        )
    return images


def check_labels(labels: Any, images: torch.Tensor, *, name: str = "labels") -> torch.Tensor:
    """``labels`` as an int64 tensor ``[B, H, W]`` matching ``images`` ``[B, 3, H, W]``.

    Args:
        labels: the tensor to check.
        images: the image batch it belongs to.
        name: the argument name used in messages (``labels``, ``target_mask`` ...).

    Returns:
        ``labels`` as int64 on the images' device.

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

    Args:
        sample_ids: ``None``, a sequence of ints or a 1-d integer tensor.
        batch: the number of images.

    Returns:
        A list of ``batch`` ints, or ``None`` when ``sample_ids`` is ``None``.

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
