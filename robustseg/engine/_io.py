"""Strict JSON, and safetensors files with embedded metadata (written atomically)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from robustseg._atomic import atomic_write_bytes, atomic_write_text
from robustseg.errors import CheckpointError

__all__ = [
    "METADATA_KEY",
    "atomic_write_bytes",
    "atomic_write_text",
    "dumps",
    "jsonable",
    "read_json",
    "read_safetensors",
    "write_safetensors",
]

# The key under which the robustseg metadata (JSON) sits in a safetensors header.
METADATA_KEY = "robustseg"


def jsonable(value: Any) -> Any:
    """``value`` made strictly JSON-serialisable (NaN/inf -> None; tuples, tensors -> lists)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, torch.Tensor):
        return jsonable(value.tolist())
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (bool, int, str)):
        return value
    return repr(value)


def dumps(value: Any, *, indent: int | None = None) -> str:
    """Strict JSON text (no NaN), keys sorted, for files."""
    return json.dumps(jsonable(value), indent=indent, sort_keys=True, allow_nan=False)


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
    """Atomically write ``tensors`` with ``metadata`` (JSON) embedded in the header."""
    from safetensors.torch import save

    data = save(_unshare(tensors), metadata={METADATA_KEY: dumps(metadata)})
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


def read_json(path: Path) -> Any:
    """Parse a JSON file.

    Raises:
        CheckpointError: missing or unparsable, naming the file.
    """
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CheckpointError(f"File '{path}' does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"File '{path}' is corrupt: {exc}") from None
