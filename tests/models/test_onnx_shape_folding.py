"""A converted graph runs its shape computation once per input signature, with the same
results, gradients, training behaviour and exports as the graph run node by node."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch

pytest.importorskip("onnx2torch")
pytest.importorskip("onnxruntime")

import onnx
from onnx import TensorProto, helper
from onnx_exports import export, run_onnxruntime, tiny_model

from robustseg.models.onnx.shape_folding import CACHED_SIGNATURES, OP_TYPES_KEY, ShapeFolding
from robustseg.models.onnx.to_torch import to_torch


def _converted(tmp_path: Path, arch: str = "segformer") -> torch.fx.GraphModule:
    path = export(tiny_model(arch), tmp_path / f"{arch}.onnx", opset=17, dynamo=False)
    module = to_torch(onnx.load(str(path)), source=str(path))
    assert isinstance(module, torch.fx.GraphModule)
    return module


def _images(*shape: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(shape, generator=torch.Generator().manual_seed(seed))


def _calls(module: torch.fx.GraphModule, op_type: str) -> list[int]:
    """A counter of the calls of the graph's first ``op_type`` module."""
    target = next(name for name, op in module.meta[OP_TYPES_KEY].items() if op == op_type)
    counter = [0]

    def count(*_: object) -> None:
        counter[0] += 1

    module.get_submodule(target).register_forward_hook(count)
    return counter


def test_folded_runs_match_the_graph_and_skip_its_shape_nodes(tmp_path: Path) -> None:
    module = _converted(tmp_path)
    folding = ShapeFolding.of(module)
    assert folding is not None and folding.moved > 100
    assert len(folding.folded.graph.nodes) < len(module.graph.nodes) - folding.moved + 10
    shape_calls = _calls(module, "Shape")
    for shape in [(2, 3, 32, 32), (1, 3, 48, 64), (2, 3, 32, 32)]:  # a miss, a miss, a hit
        x = _images(*shape).requires_grad_(True)
        folded = folding(x)
        (folded * torch.linspace(-1, 1, folded.numel()).view_as(folded)).sum().backward()
        y = x.detach().clone().requires_grad_(True)
        plain = module(y)
        (plain * torch.linspace(-1, 1, plain.numel()).view_as(plain)).sum().backward()
        assert folded.shape == (shape[0], 2, *shape[2:])
        assert torch.equal(folded, plain)
        assert x.grad is not None and y.grad is not None and torch.equal(x.grad, y.grad)
    # The plain runs call Shape 3 times, the folded runs once per new signature: 2.
    assert shape_calls[0] == 3 + 2


def test_cache_keeps_a_bounded_number_of_signatures(tmp_path: Path) -> None:
    folding = ShapeFolding.of(_converted(tmp_path))
    assert folding is not None
    for side in range(CACHED_SIGNATURES + 3):
        folding(_images(1, 3, 32, 32 + side))
    assert len(folding._values) == CACHED_SIGNATURES


def test_training_mode_updates_batch_norm_once_per_call(tmp_path: Path) -> None:
    """BatchNorm statistics (and the output) move the same on a miss and on a hit."""
    module = _converted(tmp_path, "deeplabv3").train()
    twin = copy.deepcopy(module)
    folding = ShapeFolding.of(module)
    assert folding is not None
    for seed in range(3):
        x = _images(2, 3, 32, 32, seed=seed)
        torch.testing.assert_close(folding(x), twin(x))
    assert module.state_dict().keys() == twin.state_dict().keys()
    for name, value in module.state_dict().items():
        torch.testing.assert_close(value, twin.state_dict()[name], msg=name)


def test_dtype_and_hooks_on_the_graph_itself(tmp_path: Path) -> None:
    module = _converted(tmp_path)
    folding = ShapeFolding.of(module)
    assert folding is not None
    x = _images(1, 3, 32, 32)
    expected = module(x)
    torch.testing.assert_close(folding(x), expected)
    module.double()
    torch.testing.assert_close(folding(x.double()), expected.double(), atol=1e-5, rtol=1e-5)
    seen: list[tuple[int, ...]] = []
    module.register_forward_hook(lambda _m, _i, out: seen.append(tuple(out.shape)))
    folding(x.double())
    assert seen == [(1, 2, 32, 32)]  # a hook on the graph module sees the call


def test_export_of_a_folded_graph_keeps_dynamic_sizes(tmp_path: Path) -> None:
    """Traced by the exporter, the graph computes its sizes: the file takes other sizes."""
    module = _converted(tmp_path)
    folding = ShapeFolding.of(module)
    assert folding is not None

    class Wrapped(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = module  # its parameters are the export's weights

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return folding(x)

    folding(_images(1, 3, 32, 32))  # a cached signature: tracing must not use it
    again = export(Wrapped(), tmp_path / "again.onnx", opset=17, dynamo=False)
    x = _images(2, 3, 48, 64)
    torch.testing.assert_close(run_onnxruntime(again, x), module(x), atol=1e-4, rtol=1e-4)


def _nonzero_graph() -> onnx.ModelProto:
    """y = x expanded to [4, 4] (a shape from x's shape), reshaped to [count of nonzero
    entries of x, -1] (a shape from x's values)."""
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    nodes = [
        helper.make_node("NonZero", ["x"], ["nz"], name="nonzero"),
        helper.make_node("Shape", ["nz"], ["nz_shape"], name="shape"),
        helper.make_node("Slice", ["nz_shape", "one", "two"], ["count"], name="slice"),
        helper.make_node("Concat", ["count", "minus_one"], ["target"], axis=0, name="concat"),
        helper.make_node("Shape", ["x"], ["x_shape"], name="x_shape"),
        helper.make_node("Slice", ["x_shape", "one", "two"], ["columns"], name="columns"),
        helper.make_node("Concat", ["columns", "columns"], ["four"], axis=0, name="square"),
        helper.make_node("Expand", ["x", "four"], ["wide"], name="expand"),
        helper.make_node("Reshape", ["wide", "target"], ["y"], name="reshape"),
    ]
    constants = [
        helper.make_tensor("one", TensorProto.INT64, [1], [1]),
        helper.make_tensor("two", TensorProto.INT64, [1], [2]),
        helper.make_tensor("minus_one", TensorProto.INT64, [1], [-1]),
    ]
    graph = helper.make_graph(nodes, "nonzero", [x], [y], constants)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def test_shapes_from_data_values_are_not_folded(tmp_path: Path) -> None:
    """The same input shape with another count of nonzero values gives another shape (as
    onnxruntime computes it: onnx2torch's own NonZero had its axes swapped)."""
    path = tmp_path / "nonzero.onnx"
    onnx.save(_nonzero_graph(), str(path))
    module = to_torch(onnx.load(str(path)), source=str(path))
    folding = ShapeFolding.of(module)
    assert folding is not None and folding.moved == 3  # x's Shape, Slice and Concat
    for values, rows in [([1, 0, 0, 0], 1), ([1, 2, 0, 0], 2), ([1, 2, 3, 4], 4)]:
        x = torch.tensor([values], dtype=torch.float32)
        got = folding(x)
        assert got.shape == (rows, 16 // rows)
        assert torch.equal(got, run_onnxruntime(path, x))


def test_a_tapped_shape_module_runs_every_call(tmp_path: Path) -> None:
    path = export(tiny_model("segformer"), tmp_path / "m.onnx", opset=17, dynamo=False)
    graph = onnx.load(str(path))
    op_types = to_torch(graph, source=str(path)).meta[OP_TYPES_KEY]
    shape = next(name for name, op in op_types.items() if op == "Shape")
    module = to_torch(graph, source=str(path), keep=[shape])
    folding = ShapeFolding.of(module)
    assert folding is not None
    calls = _calls(module, "Shape")  # the first Shape: the tapped one
    x = _images(1, 3, 32, 32)
    for _ in range(3):
        torch.testing.assert_close(folding(x), module(x))
    assert calls[0] == 3 + 3


def _scaled_by_a_shaped_constant() -> onnx.ModelProto:
    """y = x * ConstantOfShape(Shape(x), 2): a shape-only float value the Mul saves for
    backward."""
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", 3])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    two = helper.make_tensor("two", TensorProto.FLOAT, [1], [2.0])
    nodes = [
        helper.make_node("Shape", ["x"], ["shape"], name="shape"),
        helper.make_node("ConstantOfShape", ["shape"], ["twos"], value=two, name="twos"),
        helper.make_node("Mul", ["x", "twos"], ["y"], name="scale"),
    ]
    graph = helper.make_graph(nodes, "scaled", [x], [y])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def test_values_recorded_under_inference_mode_serve_gradient_calls() -> None:
    """An evaluation loop under inference_mode, then an attack with gradients (robustseg's
    attacks turn inference_mode off) on the same input shape."""
    module = to_torch(_scaled_by_a_shaped_constant(), source="scaled.onnx")
    folding = ShapeFolding.of(module)
    assert folding is not None and folding.moved == 2
    x = _images(4, 3)
    with torch.inference_mode():
        torch.testing.assert_close(folding(x), 2 * x)
    y = x.clone().requires_grad_(True)
    folding(y).sum().backward()
    assert y.grad is not None and torch.equal(y.grad, torch.full_like(x, 2.0))
