"""Safetensors files with robustseg metadata (JSON) embedded in their header, written atomically."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from robustseg._atomic import atomic_write_bytes, json_text
from robustseg.errors import CheckpointError

__all__ = ["METADATA_KEY", "read_safetensors", "write_safetensors"]

# The key under which the robustseg metadata (JSON) sits in a safetensors header.
METADATA_KEY = "robustseg"


def _unshare(tensors: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    # safetensors refuses tensors that share storage (tied weights): copy the repeats.
    seen: set[tuple[int, int]] = set()
    out: dict[str, torch.Tensor] = {}
    for name, tensor in tensors.items():
        tensor = tensor.detach().to("cpu").contiguous()
        key = (tensor.untyped_storage().data_ptr(), int(tensor.storage_offset()))
        if tensor.numel() and key in seen:
            tensor = tensor.clone()
        seen.add(key)
        out[name] = tensor
    return out


def write_safetensors(path: Path, tensors: Mapping[str, torch.Tensor], metadata: Any) -> None:
    """Atomically write ``tensors`` with ``metadata`` (JSON) embedded in the header.

    Args:
        path: the ``.safetensors`` file to write.
        tensors: the tensors by name (moved to the CPU; tied weights are copied).
        metadata: the robustseg metadata, written as :func:`robustseg._atomic.json_text`.

    Raises:
        TypeError: ``metadata`` holds a value that is not JSON, naming where it sits.
        RobustSegError: the file cannot be written, naming ``path``.
    """
    from safetensors.torch import save

    data = save(_unshare(tensors), metadata={METADATA_KEY: json_text(metadata)})
    atomic_write_bytes(path, data)


_PICKLE_HINT = (
    "this looks like a torch.save / pickle file; robustseg never unpickles checkpoints (that "
    "can run arbitrary code): convert trusted weights with safetensors.torch.save_file"
)


def _looks_pickled(path: Path) -> bool:
    """Whether ``path`` starts like a pickle (protocol 2+) or a torch.save zip archive."""
    try:
        with open(path, "rb") as handle:
            head = handle.read(4)
    except OSError:
        return False
    return head[:1] == b"\x80" or head == b"PK\x03\x04"


def read_safetensors(
    path: Path, *, device: str = "cpu", load_tensors: bool = True
) -> tuple[dict[str, torch.Tensor], dict[str, Any] | None]:
    """Tensors and the embedded robustseg metadata of a safetensors file.

    Raises:
        CheckpointError: the file is missing, not a safetensors file, truncated or corrupt.
    """
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"Checkpoint file '{path}' does not exist")
    try:
        tensors: dict[str, torch.Tensor] = {}
        with safe_open(str(path), framework="pt", device=device) as handle:
            header = handle.metadata() or {}
            if load_tensors:
                for key in handle.keys():  # noqa: SIM118 - safe_open is not a dict
                    tensors[key] = handle.get_tensor(key)
    except CheckpointError:
        raise
    except Exception as exc:  # safetensors raises several unrelated types
        raise CheckpointError(
            f"Checkpoint file '{path}' is corrupt or not a safetensors file: "
            f"{type(exc).__name__}: {exc}",
            hint=_PICKLE_HINT if _looks_pickled(path) else None,
        ) from None
    raw = header.get(METADATA_KEY)
    if raw is None:
        return tensors, None
    try:
        metadata = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"Checkpoint file '{path}' has corrupt metadata: {exc}") from None
    return tensors, metadata
