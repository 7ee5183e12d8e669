"""Run a converted graph with its shape computation done once per input shape.

An exported graph with dynamic axes computes every reshape's target from ``Shape`` nodes:
``Shape -> Gather -> Unsqueeze -> Concat -> Reshape``, hundreds of small integer ops per
forward (more than a third of a SegFormer's nodes) that the native model does not run. For
one input shape these values never change. :class:`ShapeFolding` runs the graph as it is
the first time it sees an input signature (shapes, dtypes, devices), recording the values
that depend only on shapes; later calls with that signature run a copy of the graph
without those nodes, the recorded values passed in.

Which values depend only on shapes is decided from the ONNX op types, conservatively: an
op's output shape counts as known from its inputs' shapes only for the ops listed here
(the value inputs that set an output shape, a ``Reshape``'s target say, must themselves be
shape-only values); any other op ends the analysis there. Random ops are never folded.

The graph module itself is not changed (its ``state_dict``, submodules and code stay
those of the conversion); the folded copy shares its submodules and constants. While an
ONNX export, a TorchScript or fx trace or ``torch.compile`` traces the graph, or when hooks
sit on the graph module itself, the graph runs as it is.
"""

from __future__ import annotations

import operator
from collections import OrderedDict
from collections.abc import Collection, Sequence
from typing import Any

import torch
from torch import fx

from robustseg.models.onnx.converters import is_exporting

__all__ = ["KEEP_KEY", "OP_TYPES_KEY", "ShapeFolding"]

#: Where :func:`~robustseg.models.onnx.to_torch.to_torch` keeps, in the converted graph's
#: ``meta``, its call_module targets' ONNX op types.
OP_TYPES_KEY = "robustseg_onnx_op_types"
#: ... and the module paths that must keep running in the forward (hidden-layer taps).
KEEP_KEY = "robustseg_keep"
#: Input signatures whose values are kept (the least recently used goes first).
CACHED_SIGNATURES = 32

# fmt: off
# Ops whose output shape follows from their inputs' shapes (and attributes) alone.
_SHAPE_FROM_SHAPES = frozenset({
    "Abs", "Acos", "Acosh", "Add", "And", "ArgMax", "ArgMin", "Asin", "Asinh", "Atan", "Atanh",
    "AveragePool", "BatchNormalization", "BitShift", "Cast", "CastLike", "Ceil", "Celu",
    "Clip", "Concat", "Conv", "ConvInteger", "ConvTranspose", "Cos", "Cosh", "CumSum",
    "DepthToSpace", "DequantizeLinear", "Div", "DynamicQuantizeLinear", "Einsum", "Elu",
    "Equal", "Erf", "Exp", "Flatten", "Floor", "Gather", "GatherElements", "GatherND", "Gelu",
    "Gemm", "GlobalAveragePool", "GlobalMaxPool", "Greater", "GreaterOrEqual",
    "GroupNormalization", "HardSigmoid", "HardSwish", "Hardmax", "Identity",
    "InstanceNormalization", "IsInf", "IsNaN", "LRN", "LayerNormalization", "LeakyRelu",
    "Less", "LessOrEqual", "Log", "LogSoftmax", "MatMul", "MatMulInteger", "Max", "MaxPool",
    "Mean", "Min", "Mish", "Mod", "Mul", "Neg", "Not", "Or", "PRelu", "Pow", "QuantizeLinear",
    "Reciprocal", "Relu", "Round", "ScatterElements", "ScatterND", "Selu", "Shape", "Shrink",
    "Sigmoid", "Sign", "Sin", "Sinh", "Size", "Softmax", "Softplus", "Softsign",
    "SpaceToDepth", "Sqrt", "Sub", "Sum", "Tan", "Tanh", "ThresholdedRelu", "Transpose",
    "Trilu", "Where", "Xor",
})
# Ops whose output shape also depends on the values of their inputs after the first (of all
# inputs for ConstantOfShape and Range): known when those inputs are shape-only values.
_SHAPE_FROM_VALUES = frozenset({
    "ConstantOfShape", "Expand", "OneHot", "Pad", "Range", "Reshape", "Resize", "Slice",
    "Split", "Squeeze", "Tile", "TopK", "Unsqueeze", "Upsample", "ReduceL1", "ReduceL2",
    "ReduceLogSum", "ReduceLogSumExp", "ReduceMax", "ReduceMean", "ReduceMin", "ReduceProd",
    "ReduceSum", "ReduceSumSquare",
})
# fmt: on
_ALL_INPUTS_SET_SHAPE = frozenset({"ConstantOfShape", "Range"})
# Ops whose value is not a function of their inputs: never folded.
_RANDOM = frozenset(
    {"Bernoulli", "Dropout", "Multinomial", "RandomNormal", "RandomNormalLike"}
    | {"RandomUniform", "RandomUniformLike"}
)


class ShapeFolding:
    """Call ``net`` (a converted graph) with its shape-only values cached per input signature.

    Use :meth:`of` to build one; it is ``None`` where the graph has nothing to fold.

    Args:
        net: the converted graph.
        static: its nodes whose value depends only on input shapes and constants.
        frontier: the static nodes a data node uses (the values recorded and passed in).
    """

    def __init__(self, net: fx.GraphModule, static: set[fx.Node], frontier: list[fx.Node]):
        self.net = net
        self.frontier = frontier
        self.folded = _folded_module(net, static, frontier)
        #: The nodes the forward no longer runs.
        self.moved = sum(1 for node in static if node.op != "get_attr")
        self._values: OrderedDict[tuple[Any, ...], tuple[Any, ...]] = OrderedDict()

    @classmethod
    def of(cls, net: torch.nn.Module) -> ShapeFolding | None:
        """The folding of ``net``, or ``None``: not a converted graph (no op types in its
        ``meta``), constants of its own outside submodules, or no shape-only value."""
        if not isinstance(net, fx.GraphModule) or OP_TYPES_KEY not in net.meta:
            return None
        if net._parameters or net._buffers:  # the folded copy could not share them
            return None
        static = _static_nodes(net, net.meta[OP_TYPES_KEY], net.meta.get(KEEP_KEY, ()))
        frontier = [
            node
            for node in net.graph.nodes
            if node in static and node.op != "get_attr" and any(u not in static for u in node.users)
        ]
        return cls(net, static, frontier) if frontier else None

    def __call__(self, *inputs: Any) -> Any:
        """``net(*inputs)``: the folded copy once this input signature has been seen."""
        net = self.net
        if _tracing() or net._forward_hooks or net._forward_pre_hooks:
            return net(*inputs)
        key = (_parameter_signature(net), *(_signature(value) for value in inputs))
        values = self._values.get(key)
        if values is None:
            output, values = self._record(inputs)
            self._values[key] = values
            if len(self._values) > CACHED_SIGNATURES:
                self._values.popitem(last=False)
            return output
        self._values.move_to_end(key)
        return self.folded(*inputs, *values)

    def _record(self, inputs: Sequence[Any]) -> tuple[Any, tuple[Any, ...]]:
        """Run ``net`` as it is (the same ops, hooks and randomness as ``net(*inputs)``),
        keeping the frontier's values."""
        recorder = _Recorder(self.net, set(self.frontier))
        output = recorder.run(*inputs)
        values = tuple(_detached(recorder.values[node]) for node in self.frontier)
        return output, values


class _Recorder(fx.Interpreter):
    """Runs a graph module node by node, keeping the values of ``wanted`` nodes."""

    def __init__(self, module: fx.GraphModule, wanted: set[fx.Node]) -> None:
        super().__init__(module)
        self.wanted = wanted
        self.values: dict[fx.Node, Any] = {}

    def run_node(self, n: fx.Node) -> Any:
        result = super().run_node(n)
        if n in self.wanted:
            self.values[n] = result
        return result


def _detached(value: Any) -> Any:
    """``value`` without autograd history; recorded under ``torch.inference_mode`` a copy
    that later calls with gradients may save for backward."""
    if not isinstance(value, torch.Tensor):
        return value
    if value.is_inference():
        with torch.inference_mode(False):
            return value.clone()
    return value.detach()


def _signature(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        return (tuple(value.shape), value.dtype, value.device)
    return (type(value), value)


def _parameter_signature(net: torch.nn.Module) -> Any:
    """The device and dtype of ``net``'s first tensor (shape-only float values follow them)."""
    first: torch.Tensor | None = next(net.parameters(), None)
    if first is None:
        first = next(net.buffers(), None)
    return None if first is None else (first.device, first.dtype)


def _tracing() -> bool:
    """Whether a tracer (ONNX export, TorchScript, fx, ``torch.compile``) runs the graph."""
    return (
        is_exporting()
        or torch.jit.is_tracing()
        or _fx_symbolic_tracing()
        or torch.compiler.is_compiling()
    )


def _fx_symbolic_tracing() -> bool:
    trace = fx._symbolic_trace
    return bool(getattr(trace, "is_fx_symbolic_tracing", trace.is_fx_tracing)())


def _static_nodes(
    net: fx.GraphModule, op_types: dict[str, str], keep: Collection[str]
) -> set[fx.Node]:
    """The nodes whose value depends only on the inputs' shapes and on constants (but for
    the modules in ``keep``, whose hooks must see every call)."""
    parameters = {name for name, _ in net.named_parameters()}
    static: set[fx.Node] = set()
    shape_known: set[fx.Node] = set()
    for node in net.graph.nodes:
        inputs = node.all_input_nodes
        all_static = bool(inputs) and all(value in static for value in inputs)
        if node.op == "placeholder":
            shape_known.add(node)
        elif node.op == "get_attr":
            shape_known.add(node)
            if str(node.target) not in parameters:
                static.add(node)
        elif node.op == "call_function" and node.target is operator.getitem:
            if all_static:
                static.add(node)
            if inputs and inputs[0] in shape_known:
                shape_known.add(node)
        elif node.op == "call_module":
            op_type = op_types.get(str(node.target), "")
            if op_type in _RANDOM:
                continue
            if str(node.target) in keep:
                all_static = False
            if op_type in ("Shape", "Size") and inputs and inputs[0] in shape_known:
                all_static = str(node.target) not in keep
            if all_static:
                static.add(node)
                shape_known.add(node)
            elif _shape_follows(op_type, node, static, shape_known):
                shape_known.add(node)
    return static


def _shape_follows(
    op_type: str, node: fx.Node, static: set[fx.Node], shape_known: set[fx.Node]
) -> bool:
    """Whether ``node``'s output shape is known from known input shapes (and shape-only
    values where the op's output shape depends on values)."""
    inputs = node.all_input_nodes
    if not all(value in shape_known for value in inputs):
        return False
    if op_type in _SHAPE_FROM_VALUES:
        first = node.args[0] if node.args and op_type not in _ALL_INPUTS_SET_SHAPE else None
        return all(value in static for value in inputs if value is not first)
    return op_type in _SHAPE_FROM_SHAPES


def _folded_module(
    net: fx.GraphModule, static: set[fx.Node], frontier: list[fx.Node]
) -> fx.GraphModule:
    """A copy of ``net`` without its static nodes: the frontier values are extra inputs.

    The copy's submodules are ``net``'s own objects (so parameters, constants, training
    mode, device moves and hooks on submodules are shared); it is not a submodule of
    anything, so ``net``'s ``state_dict`` is unchanged.
    """
    graph = fx.Graph()
    copies: dict[fx.Node, fx.Node] = {}
    nodes = list(net.graph.nodes)
    for node in nodes:
        if node.op == "placeholder":
            copies[node] = graph.node_copy(node)
    for index, node in enumerate(frontier):
        copies[node] = graph.placeholder(f"shape_value_{index}")
    for node in nodes:
        if node.op == "placeholder" or node in copies:
            continue
        if node in static and (node.op != "get_attr" or all(u in static for u in node.users)):
            continue
        copies[node] = graph.node_copy(node, lambda value: copies[value])
    graph.lint()
    folded = fx.GraphModule(net, graph)
    for name in list(folded._modules):  # share net's containers instead of copies of them
        folded._modules[name] = net._modules[name]
    return folded
