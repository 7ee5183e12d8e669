"""A stand-in converter (plain ``onnx2torch.convert``) until :mod:`robustseg.models.onnx.to_torch`
lands; :func:`robustseg.models.onnx.entry._convert` prefers that module when it exists."""

from __future__ import annotations

from typing import Any

from torch import nn

from robustseg.errors import CheckpointError
from robustseg.models.onnx._deps import require

__all__ = ["QUANTIZED_OPS", "inline_identity_weights", "is_quantized", "to_torch"]

#: Operators of INT8 graphs (QDQ, dynamic quantisation, QLinear / integer kernels).
QUANTIZED_OPS = frozenset(
    {
        "QuantizeLinear",
        "DequantizeLinear",
        "DynamicQuantizeLinear",
        "QLinearConv",
        "QLinearMatMul",
        "MatMulInteger",
        "ConvInteger",
    }
)


def is_quantized(graph: Any) -> bool:
    """Whether ``graph`` (an ``onnx.ModelProto``) holds INT8 operators."""
    return any(node.op_type in QUANTIZED_OPS for node in graph.graph.node)


def inline_identity_weights(graph: Any) -> Any:
    """A copy of ``graph`` where ``Identity`` nodes of an initializer are that initializer
    under the node's output name.

    torch's legacy exporter shares equal weights (e.g. the zero biases of a fresh model)
    through such nodes; onnx2torch wants a convolution's weights as initializers.
    """
    onnx = require("onnx")
    weights = {t.name: t for t in graph.graph.initializer}
    shared = [n for n in graph.graph.node if n.op_type == "Identity" and n.input[0] in weights]
    if not shared:
        return graph
    copy = onnx.ModelProto()
    copy.CopyFrom(graph)
    keep = [n for n in copy.graph.node if not (n.op_type == "Identity" and n.input[0] in weights)]
    del copy.graph.node[:]
    copy.graph.node.extend(keep)
    for node in shared:
        tensor = copy.graph.initializer.add()
        tensor.CopyFrom(weights[node.input[0]])
        tensor.name = node.output[0]
    return copy


def to_torch(graph: Any, *, source: str) -> nn.Module:
    """``onnx2torch.convert`` of ``graph`` (weights shared through ``Identity`` nodes
    inlined first), with one error naming ``source`` when it fails.

    Raises:
        CheckpointError: onnx2torch cannot convert the graph.
    """
    onnx2torch = require("onnx2torch")
    try:
        module: nn.Module = onnx2torch.convert(inline_identity_weights(graph))
    except Exception as exc:  # NotImplementedError for an operator, KeyError, ...
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise CheckpointError(
            f"Cannot convert the ONNX file '{source}' to torch: {type(exc).__name__}: {first}",
            hint="export it at opset 16, or install robustseg's converters",
        ) from None
    return module
