"""The device a process computes on: ``"auto"``, checked strings, ``cuda:LOCAL_RANK`` in a group."""

from __future__ import annotations

import torch

from robustseg.engine.distributed import is_distributed, local_rank
from robustseg.errors import ConfigError

__all__ = ["resolve_device"]


def resolve_device(device: str | torch.device) -> torch.device:
    """The device this process uses: ``"auto"`` and strings checked, ``cuda:LOCAL_RANK`` in a group.

    ``"auto"`` means CUDA when available, else CPU. In a process group (``torchrun``) a CUDA
    device without index becomes ``cuda:LOCAL_RANK``, so every rank of a node uses its own GPU;
    an explicit ``cuda:N`` and the CPU are kept. Resolving a resolved device again gives the
    same device.

    Args:
        device: ``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or a :class:`torch.device`.

    Returns:
        The device.

    Raises:
        ConfigError: an unknown device string, or CUDA asked for but not available.

    Example:
        >>> from robustseg.engine import resolve_device
        >>> resolve_device("cpu")
        device(type='cpu')
    """
    if isinstance(device, torch.device):
        resolved = device
    elif device == "auto":
        resolved = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        try:
            resolved = torch.device(device)
        except (RuntimeError, TypeError):
            raise ConfigError(
                "Expected argument `device` to be 'auto', 'cpu', 'cuda' or 'cuda:N', "
                f"but got {device!r}"
            ) from None
        if resolved.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError(f"Device '{device}' was asked for, but CUDA is not available")
    if is_distributed() and resolved.type == "cuda" and resolved.index is None:
        return torch.device("cuda", local_rank())
    return resolved
