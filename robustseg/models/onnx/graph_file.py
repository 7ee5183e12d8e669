"""Reading an ONNX file as data, with one clear error per way it can be wrong.

:func:`load_graph` parses the file (and its external-data files) with ``onnx`` and runs
``onnx.checker.check_model``: nothing in the file is executed (no custom-op libraries are
registered, no pickles are read). :func:`graph_io` picks the graph's image input and its
logits output.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from robustseg.errors import CheckpointError, ConfigError
from robustseg.models.onnx.dependencies import require
from robustseg.validation import close_names

__all__ = ["external_files", "graph_io", "input_shape", "load_graph", "output_shape"]

#: The first byte of a serialised ModelProto: field 1 (``ir_version``) as a varint.
_MODEL_TAG = 0x08


def _file(path: Any) -> Path:
    if not isinstance(path, (str, os.PathLike)) or not str(path):
        raise ConfigError(f"Expected argument `path` to be an ONNX file, but got {path!r}")
    file = Path(path).expanduser()
    if not file.is_file():
        raise CheckpointError(f"Expected `path`='{path}' to be an ONNX file, but it does not exist")
    return file


def _parse(file: Path) -> Any:
    """The ModelProto of ``file``, without its external data."""
    onnx = require("onnx")
    data = file.read_bytes()
    try:
        graph = onnx.load_model_from_string(data)
    except Exception as exc:  # protobuf's DecodeError and friends
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if data[:1] == bytes([_MODEL_TAG]) and len(data) > 16:
            raise CheckpointError(
                f"Cannot read `path`='{file}' as ONNX: it starts like an ONNX file but does not "
                f"parse ({first}); it is truncated or corrupt ({len(data)} bytes)",
                hint="copy or export the file again",
            ) from None
        raise CheckpointError(
            f"Cannot read `path`='{file}' as ONNX: it is not an ONNX model ({first})",
            hint="give the .onnx file written by torch.onnx.export or another exporter",
        ) from None
    if not graph.HasField("graph") or not graph.graph.output:
        raise CheckpointError(
            f"Cannot read `path`='{file}' as ONNX: it parses but holds no graph with outputs; "
            f"it is truncated or not an ONNX model ({len(data)} bytes)",
            hint="copy or export the file again",
        )
    return graph


def external_files(graph: Any, folder: Path) -> list[Path]:
    """The external-data files the initializers of ``graph`` name, relative to ``folder``."""
    onnx = require("onnx")
    names: list[str] = []
    for tensor in onnx.external_data_helper._get_all_tensors(graph):
        if tensor.data_location != onnx.TensorProto.EXTERNAL:
            continue
        location = next((e.value for e in tensor.external_data if e.key == "location"), None)
        if location and location not in names:
            names.append(location)
    return [folder / name for name in names]


def _load_external(graph: Any, file: Path) -> None:
    onnx = require("onnx")
    for needed in external_files(graph, file.parent):
        if not needed.is_file():
            raise CheckpointError(
                f"Cannot read `path`='{file}': its weights are in the external-data file "
                f"'{needed.name}', which is missing (expected at '{needed}')",
                hint="copy the external-data file next to the .onnx file",
            )
    try:
        onnx.load_external_data_for_model(graph, str(file.parent))
    except Exception as exc:  # a location escaping the folder, a short data file, ...
        raise CheckpointError(
            f"Cannot read the external data of `path`='{file}': {type(exc).__name__}: {exc}"
        ) from None


def load_graph(path: str | os.PathLike[str]) -> Any:
    """Load and check an ONNX file (``onnx.ModelProto``, external data included).

    Args:
        path: the ``.onnx`` file.

    Returns:
        The checked ``onnx.ModelProto``.

    Raises:
        ConfigError: ``path`` is not a path, or onnx is not installed.
        CheckpointError: the file does not exist, is not ONNX, is truncated, misses an
            external-data file (named), or fails ``onnx.checker.check_model`` (its first line).
    """
    file = _file(path)
    graph = _parse(file)
    _load_external(graph, file)
    onnx = require("onnx")
    try:
        onnx.checker.check_model(str(file))  # by path: also for files over 2 GB
    except Exception as exc:  # onnx.checker.ValidationError and the like
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f"The ONNX file `path`='{file}' fails onnx.checker.check_model: {first}",
            hint="export the model again (a supported opset, no custom domains)",
        ) from None
    return graph


def _graph_inputs(graph: Any) -> list[str]:
    """The graph's real inputs (old exporters also list the initializers as inputs)."""
    weights = {t.name for t in graph.graph.initializer}
    return [i.name for i in graph.graph.input if i.name not in weights]


def _pick(kind: str, name: str | None, names: list[str], path: str) -> str:
    argument = f"{kind}_name"
    if name is None:
        if len(names) == 1:
            return names[0]
        raise ConfigError(
            f"The ONNX file '{path}' has {len(names)} {kind}s {names}; give `{argument}`",
            hint=f"{argument}= one of {names}",
        )
    if not isinstance(name, str) or name not in names:
        close = close_names(str(name), names, n=3)
        more = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise ConfigError(
            f"Expected `{argument}`={name!r} to name an {kind} of the ONNX file '{path}', but "
            f"its {kind}s are {names}.{more}"
        )
    return name


def graph_io(
    graph: Any, path: str, input_name: str | None = None, output_name: str | None = None
) -> tuple[str, str]:
    """The graph's image input and logits output: the only ones, or the named ones.

    Raises:
        ConfigError: several inputs without ``input_name``, several outputs without
            ``output_name`` (listing them), or a name the graph lacks (with close names).
    """
    inputs = _pick("input", input_name, _graph_inputs(graph), path)
    outputs = _pick("output", output_name, [o.name for o in graph.graph.output], path)
    return inputs, outputs


def input_shape(graph: Any, name: str) -> list[int | None]:
    """The declared shape of input ``name``: an int per static dimension, else ``None``."""
    value = next(i for i in graph.graph.input if i.name == name)
    dims = value.type.tensor_type.shape.dim
    return [int(d.dim_value) if d.HasField("dim_value") and d.dim_value > 0 else None for d in dims]


def output_shape(graph: Any, name: str) -> list[int | None]:
    """The declared shape of output ``name`` (as :func:`input_shape`)."""
    value = next(o for o in graph.graph.output if o.name == name)
    dims = value.type.tensor_type.shape.dim
    return [int(d.dim_value) if d.HasField("dim_value") and d.dim_value > 0 else None for d in dims]
