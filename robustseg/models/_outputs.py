"""Checking that a network returned dense logits, and saying what it returned when not."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from robustseg.errors import ConfigError

__all__ = ["check_dense_logits", "describe_output"]


def describe_output(value: Any, depth: int = 0) -> str:
    """A short description of a network's output: types, shapes and keys.

    Example:
        >>> import torch
        >>> describe_output((torch.zeros(2, 3), {"aux": torch.zeros(1)}))
        'a tuple of 2: (tensor [2, 3], dict with keys [aux])'
    """
    if isinstance(value, torch.Tensor):
        return f"tensor {list(value.shape)}"
    if isinstance(value, Mapping):
        return f"dict with keys [{', '.join(str(k) for k in value)}]"
    if isinstance(value, (tuple, list)):
        kind = type(value).__name__
        if depth:
            return f"a {kind} of {len(value)}"
        inner = ", ".join(describe_output(v, depth + 1) for v in value[:4])
        return f"a {kind} of {len(value)}: ({inner}{', ...' if len(value) > 4 else ''})"
    return type(value).__name__


def check_dense_logits(logits: Any, batch: int, *, what: str, returned: Any = None) -> torch.Tensor:
    """``logits`` if it is a float tensor ``[batch, C, h, w]``, else a ConfigError saying why.

    Args:
        logits: the tensor taken from the network's output.
        batch: the input batch size.
        what: the network, as named in the error.
        returned: the network's whole output (described in the error); ``logits`` if None.

    Raises:
        ConfigError: not a tensor, not 4-D, another batch size or not floating point.
    """
    if (
        isinstance(logits, torch.Tensor)
        and logits.ndim == 4
        and logits.shape[0] == batch
        and logits.is_floating_point()
    ):
        return logits
    shown = describe_output(logits if returned is None else returned)
    raise ConfigError(
        f"Expected {what} to return dense logits [B, C, h, w] with B={batch}, but it "
        f"returned {shown}",
        hint="robustseg needs per-pixel class scores at some resolution; pick the logits "
        "with output_key= or wrap the network so that it returns them",
    )
