"""Export a robustseg checkpoint: its model, its class names and its digest in the file."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from robustseg._digest import file_sha256
from robustseg.errors import CheckpointError
from robustseg.export.onnx_export import ExportReport, export_onnx
from robustseg.models.base import SegModel
from robustseg.models.checkpoint import load_model
from robustseg.models.checkpoint_entry import checkpoint_file

__all__ = ["checkpoint_class_names", "checkpoint_source", "export_checkpoint"]


def checkpoint_class_names(metadata: Mapping[str, Any]) -> list[str] | None:
    """The class names of the data a checkpoint was trained on (``None``: not recorded)."""
    for key in ("dataset", "val_dataset"):
        described = metadata.get(key)
        names = described.get("class_names") if isinstance(described, Mapping) else None
        if isinstance(names, list) and all(isinstance(n, str) for n in names):
            return names
    return None


def checkpoint_source(path: str | os.PathLike[str]) -> dict[str, Any]:
    """``{"checkpoint": path, "sha256": digest}`` of a checkpoint file, as an export records it."""
    return {"checkpoint": Path(path).as_posix(), "sha256": file_sha256(path)}


def export_checkpoint(
    path: str | os.PathLike[str], out: str | os.PathLike[str], **options: Any
) -> ExportReport:
    """Export the model of a robustseg checkpoint to ``out`` (see
    :func:`~robustseg.export.onnx_export.export_onnx` for ``options``).

    Args:
        path: a ``.safetensors`` checkpoint, its ``.json`` sidecar, ``DIR/best`` or a run
            folder (:func:`~robustseg.models.checkpoint_entry.checkpoint_file`).
        out: the ``.onnx`` file.
        options: ``export_onnx``'s keyword arguments (``class_names`` and ``source`` are the
            checkpoint's).

    Returns:
        The :class:`~robustseg.export.onnx_export.ExportReport`.

    Raises:
        CheckpointError: no checkpoint at ``path``, a corrupt one, or one that is not a
            segmentation model.
        ExportError: see ``export_onnx``.
    """
    file = checkpoint_file(path)
    model, metadata = load_model(file)
    if not isinstance(model, SegModel):
        raise CheckpointError(
            f"Expected checkpoint '{file}' to hold a SegModel, but it holds a "
            f"{type(model).__name__}"
        )
    return export_onnx(
        model,
        out,
        class_names=checkpoint_class_names(metadata),
        source=checkpoint_source(file),
        **options,
    )
