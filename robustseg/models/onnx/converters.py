"""robustseg's own onnx2torch converters, for the ops onnx2torch lacks or gets wrong.

What current exporters write and onnx2torch 1.5 does not convert (found by exporting SegFormer,
DeepLabV3, PSPNet and Unet at opsets 16-18 with the legacy and the dynamo exporter):

- ``LayerNormalization`` v17: onnx2torch sizes ``nn.LayerNorm`` from the input's inferred
  shape, which is ``[0]`` on a dynamic axis; here the shape is taken from the input at run time.
- ``Resize`` v18 / v19 (new ``axes``, ``antialias``, ``keep_aspect_ratio_policy`` attributes),
  and v11 / v13, whose onnx2torch module reads its ``sizes`` as Python ints: re-exported to
  ONNX (a fine-tuned graph), they become constants of the traced size.
- ``ReduceMean``, ``ReduceMax``, ... v18 (the axes moved from an attribute to an input).
- ``Conv`` whose weight is a graph value, not an initializer (a quantised graph's
  ``DequantizeLinear`` output): onnx2torch only converts a Conv with initializer weights.
- ``Reshape`` with ``allowzero=1`` (the dynamo exporter writes it; a 0 in the shape is then
  a zero-sized axis, not "keep this axis").
- ``NonZero`` v9 / v13: onnx2torch returns ``torch.nonzero``'s ``[count, rank]``, ONNX's
  output is ``[rank, count]``.
- Versions that only widened the accepted types (``GreaterOrEqual`` v16, ``Constant`` v19,
  ``Reshape`` v19, ...): onnx2torch's converter of the previous version is reused.

:func:`register_converters` adds them once; calling it again does nothing.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["is_exporting", "register_converters"]


@functools.cache
def _export_flags() -> Callable[[], bool] | None:
    """The flags :func:`torch.onnx.is_in_onnx_export` reads, found once (it imports two
    modules on every call, and the converted graph asks once per node)."""
    try:
        from torch.onnx._internal.exporter import _flags
        from torch.onnx._internal.torchscript_exporter._globals import GLOBALS
    except ImportError:  # another torch layout: ask torch every time
        return None
    return lambda: bool(GLOBALS.in_onnx_export or _flags._is_onnx_exporting)


def is_exporting() -> bool:
    """Whether an ONNX export is tracing the converted graph (sizes must stay traced)."""
    flags = _export_flags()
    return flags() if flags is not None else torch.onnx.is_in_onnx_export()


# (op, version that only widened types) -> the earlier version whose converter still fits.
_SAME_AS_EARLIER = {
    ("Constant", 19): 13,
    ("Constant", 21): 13,
    ("GreaterOrEqual", 16): 12,
    ("LessOrEqual", 16): 12,
    ("Identity", 19): 16,
    ("Identity", 21): 16,
    ("Shape", 19): 15,
    ("Shape", 21): 15,
    ("Cast", 19): 13,
    ("Cast", 21): 13,
    ("Transpose", 21): 13,
    ("Flatten", 21): 13,
    ("Unsqueeze", 21): 13,
    ("Equal", 19): 13,
}
_REDUCE_V18 = {
    "ReduceMean": torch.mean,
    "ReduceMax": torch.amax,
    "ReduceMin": torch.amin,
    "ReduceProd": None,
    "ReduceL1": lambda x, dim, keepdim: x.abs().sum(dim=dim, keepdim=keepdim),
    "ReduceL2": lambda x, dim, keepdim: x.square().sum(dim=dim, keepdim=keepdim).sqrt(),
    "ReduceLogSum": lambda x, dim, keepdim: x.sum(dim=dim, keepdim=keepdim).log(),
    "ReduceLogSumExp": torch.logsumexp,
    "ReduceSumSquare": lambda x, dim, keepdim: x.square().sum(dim=dim, keepdim=keepdim),
}
_done = False


def set_converter(op_type: str, version: int, converter: Callable[..., Any]) -> None:
    """Register ``converter`` for ``op_type`` at ``version`` in onnx2torch, replacing any.

    onnx2torch's public ``add_converter`` refuses to replace a converter, and the
    LayerNormalization v17 one must be replaced, so this writes its registry directly.
    """
    from onnx2torch.node_converters import registry

    key = registry.OperationDescription(domain="", operation_type=op_type, version=version)
    registry._CONVERTER_REGISTRY[key] = converter


def _result(module: nn.Module, node: Any, inputs: Sequence[str] | None = None) -> Any:
    from onnx2torch.utils.common import OnnxMapping, OperationConverterResult

    mapping = OnnxMapping(
        inputs=tuple(node.input_values if inputs is None else inputs),
        outputs=tuple(node.output_values),
    )
    return OperationConverterResult(torch_module=module, onnx_mapping=mapping)


def _initializer(graph: Any, name: str) -> torch.Tensor | None:
    tensor = graph.initializers.get(name) if name else None
    return None if tensor is None else tensor.to_torch()


class LayerNorm(nn.Module):
    """ONNX ``LayerNormalization``: normalise over the input's axes from ``axis`` on.

    The normalised shape is read from the input at run time (dynamic axes stay dynamic); the
    scale and bias, when they are initializers, are parameters of this module.
    """

    def __init__(
        self, axis: int, eps: float, weight: torch.Tensor | None, bias: torch.Tensor | None
    ) -> None:
        super().__init__()
        self.axis, self.eps = axis, eps
        self.weight = None if weight is None else nn.Parameter(weight.clone())
        self.bias = None if bias is None else nn.Parameter(bias.clone())

    def forward(
        self,
        x: torch.Tensor,
        weight: torch.Tensor | None = None,
        bias: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Layer-normalised ``x`` (``weight``/``bias`` given when they are graph values)."""
        weight = self.weight if weight is None else weight
        bias = self.bias if bias is None else bias
        if is_exporting():
            return _traceable_layer_norm(x, self.axis, weight, bias, self.eps)
        shape = x.shape[self.axis :]
        weight = None if weight is None else weight.expand(shape)
        bias = None if bias is None else bias.expand(shape)
        return F.layer_norm(x, shape, weight, bias, self.eps)


def _traceable_layer_norm(
    x: torch.Tensor,
    axis: int,
    weight: torch.Tensor | None,
    bias: torch.Tensor | None,
    eps: float,
) -> torch.Tensor:
    """Layer norm from reductions, for torch's ONNX exporters: ``F.layer_norm`` needs a
    constant normalised shape, which a shape read from a dynamic input is not."""
    dims = tuple(range(axis % x.dim(), x.dim()))
    mean = x.mean(dims, keepdim=True)
    centred = x - mean
    out = centred / torch.sqrt((centred * centred).mean(dims, keepdim=True) + eps)
    out = out if weight is None else out * weight
    return out if bias is None else out + bias


def _layer_norm(node: Any, graph: Any) -> Any:
    names = list(node.input_values) + [""] * (3 - len(node.input_values))
    if any(node.output_values[1:]):
        raise NotImplementedError("LayerNormalization's Mean / InvStdDev outputs")
    weight, bias = _initializer(graph, names[1]), _initializer(graph, names[2])
    attributes = node.attributes
    axis, eps = attributes.get("axis", -1), attributes.get("epsilon", 1e-5)
    if weight is not None and (bias is not None or not names[2]):
        return _result(LayerNorm(axis, eps, weight, bias), node, [names[0]])
    return _result(LayerNorm(axis, eps, None, None), node)


class ReduceV18(nn.Module):
    """ONNX ``Reduce*`` from opset 18 on, where the axes are an (optional) input."""

    def __init__(self, op_type: str, keepdims: bool, noop_with_empty_axes: bool) -> None:
        super().__init__()
        self.op_type, self.keepdims, self.noop = op_type, keepdims, noop_with_empty_axes

    def forward(self, x: torch.Tensor, axes: torch.Tensor | None = None) -> torch.Tensor:
        """``x`` reduced over ``axes`` (all axes when none are given, unless a no-op)."""
        if axes is None or axes.numel() == 0:
            if self.noop:
                return x
            dims = list(range(x.dim()))
        else:
            dims = sorted(int(a) % x.dim() for a in axes.reshape(-1).tolist())
        if self.op_type == "ReduceProd":
            for dim in reversed(dims):
                x = x.prod(dim=dim, keepdim=self.keepdims)
            return x
        reduce = _REDUCE_V18[self.op_type]
        assert reduce is not None
        result: torch.Tensor = reduce(x, dim=dims, keepdim=self.keepdims)
        return result


def _reduce_v18(node: Any, graph: Any) -> Any:
    del graph
    attributes = node.attributes
    module = ReduceV18(
        node.operation_type,
        bool(attributes.get("keepdims", 1)),
        bool(attributes.get("noop_with_empty_axes", 0)),
    )
    return _result(module, node)


_LINEAR_MODES = {1: "linear", 2: "bilinear", 3: "trilinear"}


def _torch_mode(attributes: dict[str, Any]) -> tuple[str, bool | None]:
    """torch's ``interpolate`` mode and ``align_corners`` for a Resize node's attributes.

    Raises:
        NotImplementedError: a combination torch's interpolation does not reproduce.
    """
    mode = attributes.get("mode", "nearest")
    transform = attributes.get("coordinate_transformation_mode", "half_pixel")
    if attributes.get("antialias", 0) or attributes.get("exclude_outside", 0):
        raise NotImplementedError("Resize with antialias or exclude_outside")
    if attributes.get("keep_aspect_ratio_policy", "stretch") != "stretch":
        raise NotImplementedError("Resize with keep_aspect_ratio_policy other than stretch")
    if mode == "nearest":
        nearest = attributes.get("nearest_mode", "round_prefer_floor")
        if transform == "asymmetric" and nearest == "floor":
            return "nearest", None
        if transform in ("half_pixel", "pytorch_half_pixel") and nearest == "round_prefer_ceil":
            return "nearest-exact", None
        raise NotImplementedError(f"nearest Resize with {transform} / {nearest}")
    if mode in ("linear", "cubic") and transform in ("half_pixel", "pytorch_half_pixel"):
        return mode, False
    if mode in ("linear", "cubic") and transform == "align_corners":
        return mode, True
    raise NotImplementedError(f"Resize mode {mode} with {transform}")


def _shape_values(values: torch.Tensor) -> list[Any]:
    """A 1-D shape tensor's values as sizes: ints, or while torch exports to ONNX its traced
    elements (ints read from a tensor would become constants of the exported graph, fixing
    sizes that the converted graph computes from its input's shape)."""
    if is_exporting():
        return [values[i] for i in range(values.shape[0])]
    return [int(v) for v in values.tolist()]


class Resize(nn.Module):
    """ONNX ``Resize`` (v11 to v19) on torch's ``interpolate``: nearest, (bi)linear, bicubic."""

    def __init__(self, mode: str, align_corners: bool | None, axes: Sequence[int] | None) -> None:
        super().__init__()
        self.mode, self.align_corners = mode, align_corners
        self.axes = None if axes is None else list(axes)

    def _full(self, values: list[Any], rank: int, fill: Any) -> list[Any]:
        if self.axes is None:
            return values
        full = [fill] * rank
        for axis, value in zip(self.axes, values, strict=True):
            full[axis % rank] = value
        return full

    def forward(
        self,
        x: torch.Tensor,
        roi: torch.Tensor | None = None,
        scales: torch.Tensor | None = None,
        sizes: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``x`` resized to ``sizes`` or by ``scales`` over its spatial axes."""
        del roi  # only read by tf_crop_and_resize, which _torch_mode refuses
        mode = self.mode
        if mode in ("linear", "cubic"):
            mode = _LINEAR_MODES[x.dim() - 2] if mode == "linear" else "bicubic"
        if sizes is not None and sizes.numel():
            full = self._full(_shape_values(sizes), x.dim(), None)
            size = [s if s is not None else x.shape[i] for i, s in enumerate(full)]
            if not is_exporting() and size[:2] != list(x.shape[:2]):
                raise NotImplementedError("Resize of the batch or channel axis")
            return F.interpolate(x, size=size[2:], mode=mode, align_corners=self.align_corners)
        assert scales is not None and scales.numel(), "Resize without scales or sizes"
        factors = self._full([float(s) for s in scales.tolist()], x.dim(), 1.0)
        if factors[:2] != [1.0, 1.0]:
            raise NotImplementedError("Resize of the batch or channel axis")
        return F.interpolate(
            x, scale_factor=factors[2:], mode=mode, align_corners=self.align_corners
        )


def _resize(node: Any, graph: Any) -> Any:
    del graph
    mode, align_corners = _torch_mode(node.attributes)
    return _result(Resize(mode, align_corners, node.attributes.get("axes")), node)


class Reshape(nn.Module):
    """ONNX ``Reshape``; with ``allowzero`` a 0 in the shape is a zero-sized axis."""

    def __init__(self, allowzero: bool) -> None:
        super().__init__()
        self.allowzero = allowzero

    def forward(self, x: torch.Tensor, shape: torch.Tensor) -> torch.Tensor:
        """``x`` reshaped to ``shape`` (0 copies the input's axis unless ``allowzero``)."""
        if is_exporting():
            sizes = _shape_values(shape)
            if not self.allowzero:  # a 0 copies the input's axis (traced)
                sizes = [s + (s == 0).to(s.dtype) * x.shape[i] if i < x.dim() else s
                         for i, s in enumerate(sizes)]  # fmt: skip
            return torch.reshape(x, sizes)
        return self._reshape(x, shape)

    def _reshape(self, x: torch.Tensor, shape: torch.Tensor) -> torch.Tensor:
        sizes = [int(size) for size in shape.tolist()]
        if not self.allowzero:
            sizes = [x.shape[i] if size == 0 else size for i, size in enumerate(sizes)]
        return torch.reshape(x, sizes)


def _reshape(node: Any, graph: Any) -> Any:
    del graph
    return _result(Reshape(bool(node.attributes.get("allowzero", 0))), node)


class NonZero(nn.Module):
    """ONNX ``NonZero``: the indices of the nonzero entries as ``[rank, count]``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The indices of ``x``'s nonzero entries, one row per axis."""
        return torch.nonzero(x).t()


def _nonzero(node: Any, graph: Any) -> Any:
    del graph
    return _result(NonZero(), node)


class Conv(nn.Module):
    """ONNX ``Conv`` whose weight (and bias) are inputs of the node, computed in the graph."""

    def __init__(self, attributes: dict[str, Any], spatial: int) -> None:
        super().__init__()
        self.settings = ConvSettings.of(attributes, spatial, "Conv with a computed weight")

    def forward(
        self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The convolution of ``x`` with ``weight`` (zero padding as the node's pads)."""
        return self.settings.apply(x, weight, bias)


class ConvSettings:
    """An ONNX convolution node's padding, strides, dilations and groups, applied in torch
    (``Conv`` with a computed weight here, ``ConvInteger`` in the INT8 stand-in)."""

    def __init__(
        self,
        pads: list[int],
        stride: list[int],
        dilation: list[int],
        groups: int,
        conv: Callable[..., torch.Tensor],
    ) -> None:
        self.pads, self.stride, self.dilation, self.groups = pads, stride, dilation, groups
        self.conv = conv

    @classmethod
    def of(cls, attributes: dict[str, Any], spatial: int, what: str) -> ConvSettings:
        """The settings of a node's attributes (``what`` names the node in the error).

        Raises:
            NotImplementedError: ``auto_pad`` SAME_UPPER / SAME_LOWER.
        """
        if attributes.get("auto_pad", "NOTSET") not in ("NOTSET", "VALID"):
            raise NotImplementedError(f"{what} and auto_pad SAME_*")
        pads = list(attributes.get("pads", [0] * 2 * spatial))
        # F.pad takes the last axis first: (left, right, top, bottom, ...).
        ends = reversed(range(spatial))
        return cls(
            [p for axis in ends for p in (pads[axis], pads[axis + spatial])],
            list(attributes.get("strides", [1] * spatial)),
            list(attributes.get("dilations", [1] * spatial)),
            int(attributes.get("group", 1)),
            {1: F.conv1d, 2: F.conv2d, 3: F.conv3d}[spatial],
        )

    def apply(
        self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None
    ) -> torch.Tensor:
        """The convolution, with the node's zero padding done first."""
        x = F.pad(x, self.pads)
        return self.conv(x, weight, bias, self.stride, 0, self.dilation, self.groups)


def _conv(original: Callable[..., Any]) -> Callable[..., Any]:
    """onnx2torch's Conv converter, or :class:`Conv` where the weight is not an initializer."""

    def convert(node: Any, graph: Any) -> Any:
        names = node.input_values
        if all(name in graph.initializers for name in names[1:] if name):
            return original(node, graph)
        spatial = len(node.attributes.get("kernel_shape", [])) or _rank(graph, names) - 2
        return _result(Conv(node.attributes, spatial), node)

    return convert


def _rank(graph: Any, names: Sequence[str]) -> int:
    info = graph.value_info.get(names[1]) or graph.value_info.get(names[0])
    if info is None or not info.type.tensor_type.HasField("shape"):
        raise NotImplementedError("Conv with a computed weight of unknown rank")
    return len(info.type.tensor_type.shape.dim)


def register_converters() -> None:
    """Add robustseg's converters to onnx2torch's registry (once; later calls do nothing)."""
    global _done
    if _done:
        return
    from onnx2torch.node_converters import registry

    set_converter("LayerNormalization", 17, _layer_norm)
    for version in (11, 13, 18, 19):  # onnx2torch's v11 / v13 fix traced sizes on export
        set_converter("Resize", version, _resize)
    for version in (14, 19, 21):
        set_converter("Reshape", version, _reshape)
    for version in (9, 13):
        set_converter("NonZero", version, _nonzero)
    for version in (1, 11):
        set_converter("Conv", version, _conv(registry.get_converter("Conv", version)))
    for op_type in _REDUCE_V18:
        set_converter(op_type, 18, _reduce_v18)
    for op_type in ("ReduceMax", "ReduceMin"):
        set_converter(op_type, 20, _reduce_v18)
    for (op_type, version), earlier in _SAME_AS_EARLIER.items():
        set_converter(op_type, version, registry.get_converter(op_type, earlier))
    _done = True
