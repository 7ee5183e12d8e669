"""The training batches of a fit: repeated while steps remain, unpacked, on the model's device."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

import torch
from torch import Tensor, nn

from robustseg.errors import ConfigError

__all__ = ["cycle_batches", "model_device", "unpack_batch"]


def model_device(model: nn.Module, images: Tensor) -> torch.device:
    """The device of the model's parameters (the images' for a model without any)."""
    for tensor in model.parameters():
        return tensor.device
    return images.device


def cycle_batches(batches: Iterable[Any]) -> Iterator[tuple[int, Any]]:
    """``(pass, batch)``: the batches again and again; a ConfigError when there are none."""
    passes = 0
    while True:
        count = 0
        for batch in batches:
            count += 1
            yield passes, batch
        if count == 0:
            raise ConfigError(
                "Expected argument `batches` to hold at least one (images, labels) batch, "
                + ("but it is empty" if passes == 0 else "but a second pass over it is empty"),
                hint="pass a list of batches or a DataLoader (a one-shot iterator serves one "
                "pass only: ask for at most that many steps)",
            )
        passes += 1


def unpack_batch(batch: Any, step: int) -> tuple[Tensor, Tensor]:
    """``(images, labels)`` of training batch number ``step`` (1-based).

    Raises:
        ConfigError: the batch is not a pair.
    """
    if not isinstance(batch, (tuple, list)) or len(batch) < 2:
        raise ConfigError(
            f"Expected each training batch to be a pair (images, labels), but batch {step} "
            f"is a {type(batch).__name__}",
            hint="iterate a DataLoader over a robustseg dataset, or pass [(images, labels)]",
        )
    return batch[0], batch[1]
