"""Float stand-ins for quantised ONNX graphs: fake quantisation with straight-through gradients.

A quantised file converts to a float module whose forward rounds and clamps like
onnxruntime's INT8 kernels and whose gradient is that of the dequantised float graph: the
rounding passes the gradient through unchanged (the straight-through estimator), the clamp
to the integer range zeroes it outside the range, as ``torch.fake_quantize_per_tensor_affine``
does. That clamp must keep its gradient: onnxruntime's quantiser removes a ``Relu`` before a
``QuantizeLinear`` whose range starts at 0, so the clamp is the graph's ReLU. Integers are
carried in float tensors.

- QDQ format (``quantize_static(..., quant_format=QuantFormat.QDQ)``): ``QuantizeLinear`` /
  ``DequantizeLinear``, per tensor or per axis. A ``DequantizeLinear`` of an integer
  initializer (a quantised weight) holds the dequantised weight as a float parameter and
  fake-quantises it in the forward, so fine-tuning keeps the weight on its INT8 grid.
- Dynamic format (``quantize_dynamic``): ``DynamicQuantizeLinear``, ``MatMulInteger`` and
  ``ConvInteger``; the ``Cast`` / ``Mul`` around them are ordinary float ops. The integer
  weights of ``MatMulInteger`` / ``ConvInteger`` are float parameters (integer-valued),
  rounded and clamped to their type's range in the forward.

:func:`register_quantized_ops` adds the converters once; :func:`is_quantized` tells a
quantised graph from a float one.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from robustseg.models.onnx.converters import ConvSettings, _initializer, _result, set_converter

__all__ = ["QUANTIZED_OPS", "is_quantized", "register_quantized_ops"]

#: The op types that only a quantised graph holds (ai.onnx and onnxruntime's com.microsoft).
QUANTIZED_OPS = frozenset(
    {
        "QuantizeLinear",
        "DequantizeLinear",
        "DynamicQuantizeLinear",
        "MatMulInteger",
        "ConvInteger",
        "QLinearConv",
        "QLinearMatMul",
        "QLinearAdd",
        "QLinearMul",
        "QGemm",
        "DynamicQuantizeMatMul",
        "QAttention",
    }
)
# The integer range of an ONNX tensor element type (onnx.TensorProto enum values).
_RANGES = {2: (0, 255), 3: (-128, 127), 4: (0, 65535), 5: (-32768, 32767), 6: (-(2**31), 2**31 - 1)}
_TORCH_RANGES = {
    torch.uint8: (0, 255),
    torch.int8: (-128, 127),
    torch.int16: (-32768, 32767),
    torch.int32: (-(2**31), 2**31 - 1),
}
_done = False


def is_quantized(graph: Any) -> bool:
    """Whether the ONNX ``graph`` (a ``ModelProto``) holds quantised ops (INT8 / QDQ)."""
    return any(node.op_type in QUANTIZED_OPS for node in graph.graph.node)


def ste_round(x: torch.Tensor) -> torch.Tensor:
    """``round(x)`` (half to even, as onnxruntime) with the gradient of the identity."""
    return x + (torch.round(x) - x).detach()


def _along(values: torch.Tensor, axis: int, rank: int) -> torch.Tensor:
    """A per-axis ``values`` vector shaped to broadcast along ``axis`` of a rank-``rank`` tensor."""
    if values.dim() == 0 or values.numel() == 1:
        return values.reshape(())
    shape = [1] * rank
    shape[axis % rank] = -1
    return values.reshape(shape)


def _range_of(zero_point: torch.Tensor | None, output_dtype: int) -> tuple[int, int]:
    if output_dtype:
        return _RANGES[output_dtype]
    if zero_point is None:
        return _RANGES[2]  # no zero point: uint8
    return _TORCH_RANGES[zero_point.dtype]


class QuantizeLinear(nn.Module):
    """ONNX ``QuantizeLinear``: ``clamp(round(x / scale) + zero_point)``, straight through."""

    def __init__(self, axis: int, low: int, high: int) -> None:
        super().__init__()
        self.axis, self.low, self.high = axis, low, high

    def forward(
        self, x: torch.Tensor, scale: torch.Tensor, zero_point: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The quantised ``x`` (integer values in a float tensor)."""
        q = ste_round(x / _along(scale, self.axis, x.dim()))
        if zero_point is not None:
            q = q + _along(zero_point, self.axis, x.dim()).to(q.dtype)
        return q.clamp(self.low, self.high)


class DequantizeLinear(nn.Module):
    """ONNX ``DequantizeLinear`` of a graph value: ``(x - zero_point) * scale``."""

    def __init__(self, axis: int) -> None:
        super().__init__()
        self.axis = axis

    def forward(
        self, x: torch.Tensor, scale: torch.Tensor, zero_point: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The dequantised ``x``."""
        x = x.to(scale.dtype)
        if zero_point is not None:
            x = x - _along(zero_point, self.axis, x.dim()).to(x.dtype)
        return x * _along(scale, self.axis, x.dim())


class DequantizedWeight(nn.Module):
    """``DequantizeLinear`` of a quantised weight: a float parameter, fake-quantised."""

    def __init__(
        self, quantized: torch.Tensor, scale: torch.Tensor, zero_point: torch.Tensor, axis: int
    ) -> None:
        super().__init__()
        self.low, self.high = _TORCH_RANGES[quantized.dtype]
        rank = quantized.dim()
        self.register_buffer("scale", _along(scale.float(), axis, rank).clone())
        self.register_buffer("zero_point", _along(zero_point.float(), axis, rank).clone())
        self.scale: torch.Tensor
        self.zero_point: torch.Tensor
        self.weight = nn.Parameter((quantized.float() - self.zero_point) * self.scale)

    def forward(self) -> torch.Tensor:
        """The weight on its quantisation grid (straight-through for fine-tuning)."""
        q = (ste_round(self.weight / self.scale) + self.zero_point).clamp(self.low, self.high)
        return (q - self.zero_point) * self.scale


def _quantize_linear(node: Any, graph: Any) -> Any:
    names = list(node.input_values) + [""] * (3 - len(node.input_values))
    attributes = node.attributes
    if attributes.get("block_size", 0):
        raise NotImplementedError("blocked QuantizeLinear (block_size)")
    low, high = _range_of(_initializer(graph, names[2]), attributes.get("output_dtype", 0))
    return _result(QuantizeLinear(attributes.get("axis", 1), low, high), node)


def _dequantize_linear(node: Any, graph: Any) -> Any:
    names = list(node.input_values) + [""] * (3 - len(node.input_values))
    axis = node.attributes.get("axis", 1)
    if node.attributes.get("block_size", 0):
        raise NotImplementedError("blocked DequantizeLinear (block_size)")
    quantized, scale = _initializer(graph, names[0]), _initializer(graph, names[1])
    zero_point = _initializer(graph, names[2])
    if quantized is not None and scale is not None and quantized.dtype in _TORCH_RANGES:
        if zero_point is None:
            zero_point = torch.zeros((), dtype=quantized.dtype) if not names[2] else None
        if zero_point is not None:
            return _result(DequantizedWeight(quantized, scale, zero_point, axis), node, [])
    return _result(DequantizeLinear(axis), node)


class DynamicQuantizeLinear(nn.Module):
    """ONNX ``DynamicQuantizeLinear``: uint8 quantisation with the range of ``x`` (and 0).

    Returns ``(y, scale, zero_point)``; ``scale`` and ``zero_point`` are detached, so the
    gradient is that of the dequantised float graph.
    """

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The quantised ``x``, its scale and zero point (as onnxruntime computes them)."""
        low = torch.clamp(x.detach().min(), max=0.0)
        high = torch.clamp(x.detach().max(), min=0.0)
        scale = (high - low) / 255.0
        scale = torch.where(scale == 0, torch.ones_like(scale), scale)
        zero_point = torch.round(-low / scale).clamp(0, 255)
        y = (ste_round(x / scale) + zero_point).clamp(0, 255)
        return y, scale, zero_point


class IntegerWeight(nn.Module):
    """An integer weight (``MatMulInteger`` / ``ConvInteger``) as an integer-valued parameter."""

    def __init__(self, quantized: torch.Tensor, zero_point: torch.Tensor | None) -> None:
        super().__init__()
        self.low, self.high = _TORCH_RANGES[quantized.dtype]
        self.weight = nn.Parameter(quantized.float())
        zero = torch.zeros(()) if zero_point is None else zero_point.float()
        self.register_buffer("zero_point", zero.clone())
        self.zero_point: torch.Tensor

    def centred(self, rank_axis: int | None = None) -> torch.Tensor:
        """``round(clamp(weight)) - zero_point``; a per-channel zero point along ``rank_axis``."""
        zero_point = self.zero_point
        if rank_axis is not None:
            zero_point = _along(zero_point, rank_axis, self.weight.dim())
        weight = ste_round(self.weight).clamp(self.low, self.high)
        return weight - zero_point


class MatMulInteger(nn.Module):
    """ONNX ``MatMulInteger`` of an activation and an integer weight, in float."""

    def __init__(self, weight: IntegerWeight) -> None:
        super().__init__()
        self.b = weight

    def forward(self, a: torch.Tensor, a_zero_point: torch.Tensor | None = None) -> torch.Tensor:
        """``(a - a_zero_point) @ (b - b_zero_point)``."""
        if a_zero_point is not None:
            a = a - a_zero_point.to(a.dtype)
        return torch.matmul(a, self.b.centred())


class ConvInteger(nn.Module):
    """ONNX ``ConvInteger`` of an activation and an integer weight, in float."""

    def __init__(self, weight: IntegerWeight, attributes: dict[str, Any]) -> None:
        super().__init__()
        self.w = weight
        self.settings = ConvSettings.of(attributes, weight.weight.dim() - 2, "ConvInteger")

    def forward(self, x: torch.Tensor, x_zero_point: torch.Tensor | None = None) -> torch.Tensor:
        """``conv(x - x_zero_point, w - w_zero_point)`` (padding holds the zero point)."""
        if x_zero_point is not None:
            x = x - x_zero_point.to(x.dtype)
        return self.settings.apply(x, self.w.centred(rank_axis=0), None)


def _integer_op(node: Any, graph: Any) -> Any:
    names = list(node.input_values) + [""] * (4 - len(node.input_values))
    weight = _initializer(graph, names[1])
    if weight is None or weight.dtype not in _TORCH_RANGES:
        raise NotImplementedError(f"{node.operation_type} whose second input is not a weight")
    integer_weight = IntegerWeight(weight, _initializer(graph, names[3]))
    if names[3] and _initializer(graph, names[3]) is None:
        raise NotImplementedError(f"{node.operation_type} with a computed weight zero point")
    if node.operation_type == "MatMulInteger":
        module: nn.Module = MatMulInteger(integer_weight)
    else:
        module = ConvInteger(integer_weight, node.attributes)
    inputs = [names[0]] + ([names[2]] if names[2] else [])
    return _result(module, node, inputs)


def _dynamic_quantize_linear(node: Any, graph: Any) -> Any:
    del graph
    return _result(DynamicQuantizeLinear(), node)


def register_quantized_ops() -> None:
    """Add the quantised-op converters to onnx2torch's registry (once)."""
    global _done
    if _done:
        return
    for version in (10, 13, 19, 21):
        set_converter("QuantizeLinear", version, _quantize_linear)
        set_converter("DequantizeLinear", version, _dequantize_linear)
    set_converter("DynamicQuantizeLinear", 11, _dynamic_quantize_linear)
    set_converter("MatMulInteger", 10, _integer_op)
    set_converter("ConvInteger", 10, _integer_op)
    _done = True
