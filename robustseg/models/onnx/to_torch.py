"""Convert an ONNX graph to a differentiable torch module.

The converter is onnx2torch: it builds a ``torch.fx.GraphModule`` out of torch modules, one
per ONNX node, from the graph's data alone (no code in the file is run, nothing is
pickled), so attacks get exact gradients of the deployed graph. onnx2torch lacks or gets
wrong a few ops that current exporters write; robustseg registers its own converters for
them (:mod:`robustseg.models.onnx.converters`, and :mod:`~robustseg.models.onnx.quantized_ops`
for INT8 graphs, converted to their fake-quantised float stand-in).

Before conversion the graph is normalised (a copy; the caller's graph is left as it is):
``Constant`` nodes become initializers, and the ``Identity`` nodes the legacy exporter puts
on shared initializers become initializers of their own (onnx2torch needs a Conv's weight
to be an initializer). After conversion every floating initializer that is a weight (of
Conv, Gemm, MatMul, a normalisation, an Add bias or a Mul scale) is an ``nn.Parameter``, so
the converted graph can be fine-tuned; parameter names follow the file's node order, so two
conversions of one file have the same ``state_dict`` keys.
"""

from __future__ import annotations

from collections.abc import Callable, Collection
from typing import Any

import torch
from torch import nn

from robustseg.errors import CheckpointError, ConfigError
from robustseg.models.onnx.fusion import fuse_decompositions
from robustseg.models.onnx.shape_folding import KEEP_KEY, OP_TYPES_KEY

__all__ = ["to_torch"]

# Ops whose floating initializer inputs are weights (trainable parameters after conversion).
_WEIGHT_OPS = frozenset(
    {
        "Conv",
        "ConvTranspose",
        "Gemm",
        "MatMul",
        "LayerNormalization",
        "BatchNormalization",
        "InstanceNormalization",
        "PRelu",
    }
)
# Ops whose non-scalar floating initializer inputs are weights (a bias, a decomposed scale).
_BIAS_OPS = frozenset({"Add", "Mul"})
_INSTALL = 'pip install "robustseg[onnx]"'


def to_torch(graph: Any, *, source: str, keep: Collection[str] = ()) -> nn.Module:
    """A torch module computing the ONNX ``graph`` (a ``ModelProto``), with gradients.

    Quantised graphs (QDQ or dynamic INT8) convert to their float stand-in: fake
    quantisation in the forward, the dequantised float graph's gradient. The exporters'
    decompositions of linear layers and GELU are fused back into one op each
    (:mod:`~robustseg.models.onnx.fusion`); the module's ``meta`` keeps its nodes' ONNX op
    types (for :class:`~robustseg.models.onnx.shape_folding.ShapeFolding`).

    Args:
        graph: the loaded ONNX model.
        source: where the graph came from (a file path), named in error messages.
        keep: module paths (of the converted graph) to leave as they are: hidden-layer
            taps, whose hooks must keep firing.

    Returns:
        A ``torch.fx.GraphModule`` in eval mode; it takes the graph's inputs in order and
        returns its output (a tuple when the graph has several).

    Raises:
        ConfigError: onnx / onnx2torch are not installed.
        CheckpointError: the graph holds an op robustseg cannot convert (the message names
            the op, its version, the node and an opset to export with), or conversion failed.
    """
    convert = _onnx2torch_convert()
    prepared = _prepare(graph)
    _check_ops(prepared, source)
    try:
        module: nn.Module = convert(prepared)
    except (NotImplementedError, KeyError, ValueError, RuntimeError, TypeError) as exc:
        raise CheckpointError(
            f"Could not convert the ONNX graph in {source} to torch: {type(exc).__name__}: {exc}",
            hint="re-export with torch.onnx.export(..., dynamo=False, opset_version=17)",
        ) from exc
    op_types = _op_types(prepared)
    _promote_weights(module, op_types)
    if isinstance(module, torch.fx.GraphModule):
        fuse_decompositions(module, op_types, frozenset(keep))
        module.meta[OP_TYPES_KEY] = op_types
        module.meta[KEEP_KEY] = frozenset(keep)
    return module.eval()


def _onnx2torch_convert() -> Any:
    try:
        import onnx  # noqa: F401
        from onnx2torch import convert
    except ImportError as exc:
        raise ConfigError(
            f"Converting an ONNX graph needs onnx and onnx2torch ({exc})", hint=_INSTALL
        ) from exc
    from robustseg.models.onnx.converters import register_converters
    from robustseg.models.onnx.quantized_ops import register_quantized_ops

    register_converters()
    register_quantized_ops()
    return convert


def _constant_tensor(node: Any) -> Any:
    """The TensorProto a ``Constant`` node holds, or None for string / sparse constants."""
    import numpy as np
    import onnx
    from onnx import numpy_helper

    if len(node.attribute) != 1:
        return None
    attribute = node.attribute[0]
    name = node.output[0]
    if attribute.name == "value":
        tensor = onnx.TensorProto()
        tensor.CopyFrom(attribute.t)
        tensor.name = name
        return tensor
    values: dict[str, Callable[[Any], np.ndarray]] = {
        "value_float": lambda a: np.array(a.f, dtype=np.float32),
        "value_floats": lambda a: np.array(list(a.floats), dtype=np.float32),
        "value_int": lambda a: np.array(a.i, dtype=np.int64),
        "value_ints": lambda a: np.array(list(a.ints), dtype=np.int64),
    }
    if attribute.name not in values:
        return None
    return numpy_helper.from_array(values[attribute.name](attribute), name)


def _prepare(graph: Any) -> Any:
    """A copy of ``graph`` with Constant nodes and Identity-of-initializer nodes folded."""
    import onnx

    model = onnx.ModelProto()
    model.CopyFrom(graph)
    initializers = {tensor.name: tensor for tensor in model.graph.initializer}
    outputs = {value.name for value in model.graph.output}
    kept = []
    for node in model.graph.node:
        tensor = None
        if node.op_type == "Constant" and node.domain in ("", "ai.onnx"):
            tensor = _constant_tensor(node)
        elif node.op_type == "Identity" and node.input[0] in initializers:
            tensor = onnx.TensorProto()
            tensor.CopyFrom(initializers[node.input[0]])
            tensor.name = node.output[0]
        if tensor is None or node.output[0] in outputs:
            kept.append(node)
            continue
        model.graph.initializer.append(tensor)
        initializers[tensor.name] = model.graph.initializer[-1]
    del model.graph.node[:]
    model.graph.node.extend(kept)
    return model


def _since_version(op_type: str, domain: str, opset: int) -> int | None:
    from onnx import defs

    try:
        return int(defs.get_schema(op_type, opset, domain).since_version)
    except Exception:  # unknown op or domain: onnx's SchemaError, or RuntimeError
        return None


def _suggest_opset(op_type: str, domain: str, opset: int) -> str:
    """Where to go when ``op_type`` has no converter at ``opset``: an opset that has one."""
    from onnx2torch.node_converters import registry

    def converts(version: int | None) -> bool:
        key = registry.OperationDescription(domain, op_type, version or 0)
        return version is not None and key in registry._CONVERTER_REGISTRY

    for lower in range(opset - 1, 6, -1):
        if converts(_since_version(op_type, domain, lower)):
            return (
                f"export with opset_version={lower} (torch.onnx.export(..., dynamo=False, "
                f"opset_version={lower})): {op_type} converts at that opset"
            )
    if op_type.startswith("QLinear") or domain == "com.microsoft":
        return (
            "quantise with onnxruntime's quantize_static(..., quant_format=QuantFormat.QDQ) "
            "or quantize_dynamic, whose ops robustseg converts, or enter the float graph"
        )
    return f"export the model without {op_type}, or enter the torch model instead of the graph"


def _check_ops(model: Any, source: str) -> None:
    """Raise one CheckpointError for the first node whose op has no converter."""
    from onnx2torch.node_converters import registry

    opsets = {entry.domain or "": entry.version for entry in model.opset_import}
    for node in model.graph.node:
        domain = "" if node.domain == "ai.onnx" else node.domain
        opset = opsets.get(domain, 0)
        version = _since_version(node.op_type, domain, opset) or opset
        key = registry.OperationDescription(domain, node.op_type, version)
        if key in registry._CONVERTER_REGISTRY:
            continue
        where = f"domain '{domain}'" if domain else "ai.onnx"
        raise CheckpointError(
            f"ONNX file {source}: op {node.op_type} ({where} version {version}, file opset "
            f"{opset}) at node '{node.name or '(unnamed)'}' has no torch converter",
            hint=_suggest_opset(node.op_type, domain, opset),
        )


def _op_types(model: Any) -> dict[str, str]:
    """fx module name (onnx2torch's node name) -> ONNX op type."""
    from onnx2torch.onnx_graph import OnnxGraph

    return {name: node.operation_type for name, node in OnnxGraph(model.graph).nodes.items()}


def _is_weight(op_type: str, tensor: torch.Tensor) -> bool:
    if not tensor.is_floating_point():
        return False
    return op_type in _WEIGHT_OPS or (op_type in _BIAS_OPS and tensor.numel() > 1)


def _promote_weights(module: nn.Module, op_types: dict[str, str]) -> None:
    """Turn the floating initializer buffers that feed a weight op into parameters."""
    if not hasattr(module, "initializers"):  # onnx2torch made every initializer a module's
        return
    container = module.get_submodule("initializers")
    graph = module.graph
    assert isinstance(graph, torch.fx.Graph)
    for node in graph.nodes:
        if node.op != "get_attr" or not str(node.target).startswith("initializers."):
            continue
        name = str(node.target).split(".", 1)[1]
        tensor = container._buffers.get(name)
        if tensor is None:
            continue
        users = [user for user in node.users if user.op == "call_module"]
        if any(_is_weight(op_types.get(str(user.target), ""), tensor) for user in users):
            del container._buffers[name]
            container.register_parameter(name, nn.Parameter(tensor))
