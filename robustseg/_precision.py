"""Mixed precision for attacks: the ``amp`` option (``"bf16"``, ``"fp16"`` or ``None``).

An attack with ``amp`` runs the model's forward and backward passes under
:func:`torch.autocast` in that dtype; the iterate, the step, the projection and the
returned adversarial images stay in the images' own dtype (float32), so the result is
inside the eps ball in pixel space exactly as without ``amp``. ``"bf16"`` works on CPU
and CUDA; ``"fp16"`` only on CUDA (refused elsewhere).
"""

from __future__ import annotations

import contextlib
from typing import Any

import torch

from robustseg.errors import ConfigError

__all__ = ["AMP_DTYPES", "amp_context", "check_amp"]

#: The ``amp`` values and the autocast dtype of each.
AMP_DTYPES: dict[str, torch.dtype] = {"bf16": torch.bfloat16, "fp16": torch.float16}


def check_amp(value: Any) -> str | None:
    """``value`` as an ``amp`` setting: ``None`` (full precision), ``"bf16"`` or ``"fp16"``.

    Args:
        value: the setting; ``"none"`` is read as ``None``.

    Returns:
        ``None``, ``"bf16"`` or ``"fp16"``.

    Raises:
        ConfigError: any other value.
    """
    if value is None or (isinstance(value, str) and value.lower() == "none"):
        return None
    if isinstance(value, str) and value.lower() in AMP_DTYPES:
        return value.lower()
    raise ConfigError(
        f"Expected argument `amp` to be one of 'bf16', 'fp16' or None, but got {value!r}"
    )


def amp_context(amp: str | None, device: torch.device) -> contextlib.AbstractContextManager[Any]:
    """Autocast in ``amp``'s dtype on ``device``, or a no-op for ``None``.

    Args:
        amp: a value returned by :func:`check_amp`.
        device: the device the model and images are on.

    Returns:
        A context manager.

    Raises:
        ConfigError: ``"fp16"`` on a device that is not CUDA.
    """
    if amp is None:
        return contextlib.nullcontext()
    if amp == "fp16" and device.type != "cuda":
        raise ConfigError(
            f"Expected a CUDA device for amp='fp16', but the images are on {device}",
            hint="use amp='bf16' on CPU (float16 autocast needs CUDA)",
        )
    return torch.autocast(device_type=device.type, dtype=AMP_DTYPES[amp])
