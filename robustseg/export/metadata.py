"""The metadata properties robustseg writes into an exported ONNX file, and reads back.

Every value is a string (ONNX ``metadata_props``); lists and tables are JSON:

- ``robustseg.input_range``, ``robustseg.channels``, ``robustseg.layout``: the input
  convention (:class:`~robustseg.models.onnx.convention.InputConvention`);
- ``robustseg.mean`` / ``robustseg.std``: ``[0,0,0]`` / ``[1,1,1]``, since the model's own
  normalisation is part of the graph;
- ``robustseg.num_classes``, ``robustseg.class_names`` (when the checkpoint records its
  training data's class names);
- ``robustseg.version``, ``robustseg.source`` (``{"checkpoint": path, "sha256": digest}``,
  both ``null`` for a model given without a checkpoint), ``robustseg.model_spec`` (the
  registry entry and arguments, ``null`` when unknown);
- an INT8 file adds ``robustseg.quantization`` (``{"mode": ..., "format": ...}``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from robustseg._atomic import json_text
from robustseg._version import __version__
from robustseg.errors import CheckpointError
from robustseg.models.onnx.dependencies import require

__all__ = [
    "CLASS_NAMES_KEY",
    "NUM_CLASSES_KEY",
    "QUANTIZATION_KEY",
    "SOURCE_KEY",
    "export_props",
    "read_props",
    "set_props",
    "source_digest",
]

NUM_CLASSES_KEY = "robustseg.num_classes"
CLASS_NAMES_KEY = "robustseg.class_names"
SOURCE_KEY = "robustseg.source"
QUANTIZATION_KEY = "robustseg.quantization"


def export_props(
    *,
    num_classes: int,
    class_names: Sequence[str] | None,
    source: Mapping[str, Any],
    spec: Mapping[str, Any] | None,
) -> dict[str, str]:
    """The properties of an export besides the input convention."""
    props = {
        "robustseg.mean": "[0,0,0]",
        "robustseg.std": "[1,1,1]",
        NUM_CLASSES_KEY: str(num_classes),
        "robustseg.version": __version__,
        SOURCE_KEY: json_text(dict(source)),
        "robustseg.model_spec": json_text(dict(spec) if spec is not None else None),
    }
    if class_names:
        props[CLASS_NAMES_KEY] = json_text(list(class_names))
    return props


def set_props(graph: Any, props: Mapping[str, str]) -> None:
    """Write ``props`` into the ``onnx.ModelProto`` ``graph``, replacing keys it has."""
    kept = {p.key: p.value for p in graph.metadata_props if p.key not in props}
    del graph.metadata_props[:]
    for key, value in {**kept, **props}.items():
        entry = graph.metadata_props.add()
        entry.key, entry.value = key, value


def read_props(path: str | os.PathLike[str]) -> dict[str, str]:
    """The metadata properties of the ONNX file ``path`` (its weights are not loaded).

    Raises:
        CheckpointError: the file is missing or not an ONNX model, naming it.
    """
    onnx = require("onnx")
    try:
        graph = onnx.load(os.fspath(path), load_external_data=False)
    except Exception as exc:  # onnx raises DecodeError, OSError, ...
        raise CheckpointError(
            f"Expected '{path}' to be an ONNX model, but cannot read it: {exc}"
        ) from None
    return {p.key: p.value for p in graph.metadata_props}


def source_digest(path: str | os.PathLike[str]) -> str | None:
    """The checkpoint digest recorded in an exported file's ``robustseg.source`` (``None``:
    no file there, not an ONNX file, or nothing recorded)."""
    if not Path(path).is_file():
        return None
    try:
        source = json.loads(read_props(path).get(SOURCE_KEY, "null"))
    except (CheckpointError, ValueError):
        return None
    digest = source.get("sha256") if isinstance(source, dict) else None
    return digest if isinstance(digest, str) else None
