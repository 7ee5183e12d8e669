"""Safetensors files with robustseg metadata (JSON) embedded in their header, written atomically.

The header also records the file's content digest (:func:`content_digest`: the SHA-256 of
the metadata text and of every tensor's name, dtype, shape and bytes) under
:data:`DIGEST_META_KEY`, so the file verifies on its own; :func:`read_safetensors` checks it
on every read (once per version of the file, :mod:`robustseg._digest`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import torch

from robustseg._atomic import atomic_write_bytes, json_text
from robustseg._digest import Verdict, once_per_version
from robustseg.errors import CheckpointError

__all__ = [
    "DIGEST_META_KEY",
    "METADATA_KEY",
    "content_digest",
    "read_safetensors",
    "recorded_digest",
    "safetensors_verdict",
    "write_safetensors",
]

# The key under which the robustseg metadata (JSON) sits in a safetensors header.
METADATA_KEY = "robustseg"
#: The key under which the header records the file's :func:`content_digest`.
DIGEST_META_KEY = "robustseg.content_sha256"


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


def content_digest(metadata_text: str | None, tensors: Iterable[tuple[str, torch.Tensor]]) -> str:
    """The SHA-256 of a safetensors file's content: its robustseg metadata text, then each
    tensor's name, dtype, shape and bytes in name order (independent of the file layout).

    Args:
        metadata_text: the metadata as stored in the header (``None``: none).
        tensors: ``(name, tensor)`` pairs in name order (taken one at a time, so a lazy
            iterable holds one tensor in memory).
    """
    digest = hashlib.sha256((metadata_text or "").encode("utf-8") + b"\0")
    for name, tensor in tensors:
        flat = tensor.detach().to("cpu").contiguous().reshape(-1)
        digest.update(f"{name}:{flat.dtype}:{list(tensor.shape)};".encode())
        digest.update(flat.view(torch.uint8).numpy().data)
    return digest.hexdigest()


def write_safetensors(path: Path, tensors: Mapping[str, torch.Tensor], metadata: Any) -> str:
    """Atomically write ``tensors`` with ``metadata`` (JSON) and its content digest embedded
    in the header.

    Args:
        path: the ``.safetensors`` file to write.
        tensors: the tensors by name (moved to the CPU; tied weights are copied).
        metadata: the robustseg metadata, written as :func:`robustseg._atomic.json_text`.

    Returns:
        The :func:`content_digest` recorded in the header.

    Raises:
        TypeError: ``metadata`` holds a value that is not JSON, naming where it sits.
        RobustSegError: the file cannot be written, naming ``path``.
    """
    from safetensors.torch import save

    text = json_text(metadata)
    ready = _unshare(tensors)
    digest = content_digest(text, sorted(ready.items(), key=lambda item: item[0]))
    atomic_write_bytes(path, save(ready, metadata={METADATA_KEY: text, DIGEST_META_KEY: digest}))
    return digest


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

    A file whose header records a content digest is verified first (once per version of
    the file); a file without one (written before robustseg recorded digests, or not by
    robustseg) is read as it is.

    Raises:
        CheckpointError: the file is missing, not a safetensors file, truncated or corrupt,
            or does not match its recorded digest (damaged or edited).
    """
    path = Path(path)
    if safetensors_verdict(path) is Verdict.MISMATCH:
        raise CheckpointError(
            f"Checkpoint file '{path}' {Verdict.MISMATCH.describe()}",
            hint="restore the file from a copy, or write it again (train again)",
        )
    tensors: dict[str, torch.Tensor] = {}
    with _opened(path, device) as handle:
        header = handle.metadata() or {}
        if load_tensors:
            for key in handle.keys():  # noqa: SIM118 - safe_open is not a dict
                tensors[key] = handle.get_tensor(key)
    raw = header.get(METADATA_KEY)
    if raw is None:
        return tensors, None
    try:
        metadata = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"Checkpoint file '{path}' has corrupt metadata: {exc}") from None
    return tensors, metadata


def safetensors_verdict(path: Path) -> Verdict:
    """Whether the safetensors file ``path`` matches the content digest in its header
    (:class:`~robustseg._digest.Verdict`; computed once per version of the file).

    Raises:
        CheckpointError: the file is missing, not a safetensors file, truncated or corrupt.
    """
    path = Path(path)

    def compute() -> Verdict:
        with _opened(path, "cpu") as handle:
            header = handle.metadata() or {}
            recorded = header.get(DIGEST_META_KEY)
            if recorded is None:
                return Verdict.UNRECORDED
            pairs = ((key, handle.get_tensor(key)) for key in sorted(handle.keys()))
            found = content_digest(header.get(METADATA_KEY), pairs)
        return Verdict.INTACT if found == recorded else Verdict.MISMATCH

    return once_per_version(path, "safetensors-content", compute)


def recorded_digest(path: Path) -> str | None:
    """The content digest recorded in the header of ``path`` (``None``: none recorded).

    Raises:
        CheckpointError: the file is missing, not a safetensors file, truncated or corrupt.
    """
    with _opened(Path(path), "cpu") as handle:
        found = (handle.metadata() or {}).get(DIGEST_META_KEY)
    return None if found is None else str(found)


@contextlib.contextmanager
def _opened(path: Path, device: str) -> Iterator[Any]:
    """``safe_open(path)``, its failures (any type) as one :class:`CheckpointError`."""
    from safetensors import safe_open

    if not path.is_file():
        raise CheckpointError(f"Checkpoint file '{path}' does not exist")
    try:
        with safe_open(str(path), framework="pt", device=device) as handle:
            yield handle
    except CheckpointError:
        raise
    except Exception as exc:  # safetensors raises several unrelated types
        raise CheckpointError(
            f"Checkpoint file '{path}' is corrupt or not a safetensors file: "
            f"{type(exc).__name__}: {exc}",
            hint=_PICKLE_HINT if _looks_pickled(path) else None,
        ) from None
