"""Mixed precision for train and evaluate: float16 autocast on CUDA, bfloat16 elsewhere."""

from __future__ import annotations

import contextlib
from typing import Any

import torch

__all__ = ["autocast"]


def autocast(device: torch.device, enabled: bool) -> contextlib.AbstractContextManager[Any]:
    """Mixed precision for ``device`` (float16 on CUDA, bfloat16 elsewhere) or a no-op."""
    if not enabled:
        return contextlib.nullcontext()
    dtype = torch.float16 if device.type == "cuda" else torch.bfloat16
    return torch.autocast(device_type=device.type, dtype=dtype)
