"""Exporters' linear and GELU decompositions convert back to one op each, computing the
native model's function and gradients; tapped modules and other formulas stay as they are."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import pytest
import torch

pytest.importorskip("onnx2torch")
pytest.importorskip("onnxruntime")

import onnx
import onnxruntime
from onnx import TensorProto, helper
from onnx_exports import dynamic_axes, export, run_onnxruntime, tiny_model

from robustseg.models.onnx.fusion import Attention, Gelu, Linear
from robustseg.models.onnx.shape_folding import OP_TYPES_KEY
from robustseg.models.onnx.to_torch import to_torch


def _kinds(module: torch.fx.GraphModule) -> Counter[str]:
    """How many of each module class the graph calls."""
    return Counter(
        type(module.get_submodule(str(node.target))).__name__
        for node in module.graph.nodes
        if node.op == "call_module"
    )


@pytest.mark.parametrize(
    "dynamo", [False, pytest.param(True, marks=pytest.mark.slow)], ids=["legacy", "dynamo"]
)
def test_fused_segformer_computes_the_native_function_and_gradients(
    dynamo: bool, tmp_path: Path
) -> None:
    native = tiny_model("segformer")
    path = export(native, tmp_path / "m.onnx", opset=18 if dynamo else 17, dynamo=dynamo,
                  axes_kept=dynamic_axes("segformer", dynamo))  # fmt: skip
    module = to_torch(onnx.load(str(path)), source=str(path))
    kinds = _kinds(module)
    native_kinds = Counter(type(m).__name__ for m in native.modules())
    # Every nn.Linear, attention and GELU of the native model is one op again.
    assert kinds[Linear.__name__] == native_kinds["Linear"] > 0
    assert kinds[Gelu.__name__] == native_kinds["GELUActivation"] > 0
    assert kinds[Attention.__name__] == native_kinds["SegformerLayer"] > 0
    assert kinds["OnnxErf"] == kinds["OnnxMatMul"] == kinds["Softmax"] == 0
    x = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    x_native, x_graph = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    expected, logits = native(x_native), module(x_graph)
    torch.testing.assert_close(logits, expected, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(logits.detach(), run_onnxruntime(path, x), atol=1e-5, rtol=1e-4)
    weights = torch.randn_like(expected)
    (expected * weights).sum().backward()
    (logits * weights).sum().backward()
    assert x_native.grad is not None and x_graph.grad is not None
    torch.testing.assert_close(x_graph.grad, x_native.grad, atol=1e-6, rtol=1e-4)


def test_tapped_modules_keep_their_pattern(tmp_path: Path) -> None:
    path = export(tiny_model("segformer"), tmp_path / "m.onnx", opset=17, dynamo=False)
    graph = onnx.load(str(path))
    op_types = to_torch(graph, source=str(path)).meta[OP_TYPES_KEY]
    erf = next(name for name, op in op_types.items() if op == "Erf")
    add = next(name for name, op in op_types.items() if op == "Add" and "fc1" in name)
    fused = _kinds(to_torch(graph, source=str(path)))
    module = to_torch(graph, source=str(path), keep=[erf, add])
    kinds = _kinds(module)
    assert kinds["OnnxErf"] == 1 and kinds["Gelu"] == fused["Gelu"] - 1
    assert kinds["Linear"] == fused["Linear"] - 1
    seen: list[str] = []
    for name in (erf, add):
        module.get_submodule(name).register_forward_hook(lambda *_, n=name: seen.append(n))
    module(torch.rand(1, 3, 32, 32))
    assert sorted(seen) == sorted([erf, add])


def _gelu_graph(divisor: float, half: float) -> onnx.ModelProto:
    """y = x * (1 + erf(x / divisor)) * half."""
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [2, 5])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    nodes = [
        helper.make_node("Div", ["x", "divisor"], ["scaled"], name="div"),
        helper.make_node("Erf", ["scaled"], ["erf"], name="erf"),
        helper.make_node("Add", ["erf", "one"], ["one_plus"], name="add"),
        helper.make_node("Mul", ["x", "one_plus"], ["product"], name="mul"),
        helper.make_node("Mul", ["product", "half"], ["y"], name="mul_1"),
    ]
    constants = [
        helper.make_tensor(name, TensorProto.FLOAT, [], [value])
        for name, value in (("divisor", divisor), ("one", 1.0), ("half", half))
    ]
    graph = helper.make_graph(nodes, "gelu", [x], [y], constants)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


@pytest.mark.parametrize(
    ("divisor", "half", "fused"),
    [(math.sqrt(2.0), 0.5, True), (2.0, 0.5, False), (math.sqrt(2.0), 0.25, False)],
    ids=["gelu", "other-divisor", "other-factor"],
)
def test_only_the_gelu_formula_fuses(
    divisor: float, half: float, fused: bool, tmp_path: Path
) -> None:
    path = tmp_path / "gelu.onnx"
    onnx.save(_gelu_graph(divisor, half), str(path))
    module = to_torch(onnx.load(str(path)), source=str(path))
    assert (_kinds(module)["Gelu"] == 1) is fused
    x = torch.linspace(-4, 4, 10).view(2, 5)
    torch.testing.assert_close(module(x), run_onnxruntime(path, x), atol=1e-6, rtol=1e-5)


def _attention_graph(axis: int) -> onnx.ModelProto:
    """y = softmax(q @ k_t / 4, axis) @ v: the eager attention of a model exported as is."""
    inputs = [
        helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)
        for name, shape in (("q", [2, 3, 5, 4]), ("k_t", [2, 3, 4, 6]), ("v", [2, 3, 6, 4]))
    ]
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    nodes = [
        helper.make_node("MatMul", ["q", "k_t"], ["scores"], name="scores"),
        helper.make_node("Div", ["scores", "four"], ["scaled"], name="scale"),
        helper.make_node("Softmax", ["scaled"], ["weights"], axis=axis, name="softmax"),
        helper.make_node("MatMul", ["weights", "v"], ["y"], name="mix"),
    ]
    four = helper.make_tensor("four", TensorProto.FLOAT, [], [4.0])
    graph = helper.make_graph(nodes, "attention", inputs, [y], [four])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


@pytest.mark.parametrize(("axis", "fused"), [(-1, True), (2, False)], ids=["last", "other"])
def test_eager_attention_fuses_over_the_last_axis_only(
    axis: int, fused: bool, tmp_path: Path
) -> None:
    path = tmp_path / "attention.onnx"
    onnx.save(_attention_graph(axis), str(path))
    module = to_torch(onnx.load(str(path)), source=str(path))
    assert (_kinds(module)["Attention"] == 1) is fused
    generator = torch.Generator().manual_seed(0)
    q, k_t, v = (
        torch.randn(s, generator=generator) for s in ([2, 3, 5, 4], [2, 3, 4, 6], [2, 3, 6, 4])
    )
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (expected,) = session.run(None, {"q": q.numpy(), "k_t": k_t.numpy(), "v": v.numpy()})
    torch.testing.assert_close(module(q, k_t, v), torch.from_numpy(expected), atol=1e-6, rtol=1e-5)
