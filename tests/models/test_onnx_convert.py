"""ONNX graphs from today's exporters convert to torch modules that match onnxruntime."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

pytest.importorskip("onnx2torch")
pytest.importorskip("onnxruntime")

import onnx
from onnx import TensorProto, helper
from onnx_exports import dynamic_axes, export, run_onnxruntime, sample_images, tiny_model

from robustseg.errors import CheckpointError
from robustseg.models.onnx.to_torch import to_torch

# (opset, dynamo exporter); the dynamo exporter writes opset 18.
EXPORTS = [(16, False), (17, False), (18, False), (18, True)]
# One fast case per fix: LayerNormalization v17, Identity-shared weights, Resize v18.
FAST = {("segformer", 17, False), ("deeplabv3", 16, False), ("unet", 18, False)}
CASES = [
    pytest.param(
        arch, opset, dynamo,
        id=f"{arch}-opset{opset}-{'dynamo' if dynamo else 'legacy'}",
        marks=() if (arch, opset, dynamo) in FAST else pytest.mark.slow,
    )
    for arch in ("segformer", "deeplabv3", "pspnet", "unet")
    for opset, dynamo in EXPORTS
    if arch != "pspnet" or dynamo  # the legacy exporter cannot export PSPNet (onnx_exports)
]  # fmt: skip


def _user_kind(module: torch.nn.Module) -> str:
    """The class name of a graph node's module; a binary op's torch function for onnx2torch's
    shared binary-op class (a divisor is a constant, an Add / Mul operand a weight)."""
    function = getattr(module, "math_op_function", None)
    return f"binary {function.__name__}" if function is not None else type(module).__name__


#: Users of a floating buffer that is a constant of the graph, not a weight: Resize's scales,
#: a divisor (the dynamo exporter's adaptive pooling divides by the counts of each bin).
_CONSTANT_USERS = {"Resize", "OnnxResize", "binary _onnx_div"}


def _buffers_left(module: torch.fx.GraphModule) -> list[str]:
    """Floating initializers of more than one value left as buffers, but for the input
    normalisation's mean / std and constants (the weights must be parameters)."""
    left = []
    for node in module.graph.nodes:
        if node.op != "get_attr" or node.target not in dict(module.named_buffers()):
            continue
        buffer = module.get_buffer(node.target)
        users = {_user_kind(module.get_submodule(user.target)) for user in node.users}
        weight_like = buffer.is_floating_point() and buffer.numel() > 1
        if weight_like and buffer.shape != (1, 3, 1, 1) and not users <= _CONSTANT_USERS:
            left.append(f"{node.target} {tuple(buffer.shape)} -> {sorted(users)}")
    return left


@pytest.mark.parametrize(("arch", "opset", "dynamo"), CASES)
def test_converted_graph_matches_onnxruntime_with_gradients(
    arch: str, opset: int, dynamo: bool, tmp_path: Path
) -> None:
    path = export(tiny_model(arch), tmp_path / "m.onnx", opset=opset, dynamo=dynamo,
                  axes_kept=dynamic_axes(arch, dynamo))  # fmt: skip
    module = to_torch(onnx.load(str(path)), source=str(path))
    x = sample_images(arch, dynamo).requires_grad_(True)
    logits = module(x)
    expected = run_onnxruntime(path, x)
    assert logits.shape == expected.shape == (len(x), 2, *x.shape[-2:])
    assert (logits.detach() - expected).abs().max() < 1e-4
    (logits * torch.randn_like(logits)).sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    assert isinstance(module, torch.fx.GraphModule)
    assert _buffers_left(module) == []
    assert all(p.requires_grad for p in module.parameters())


def test_fine_tuning_changes_logits_and_state_dict_round_trips(tmp_path: Path) -> None:
    path = export(tiny_model("segformer"), tmp_path / "m.onnx", opset=17, dynamo=False)
    graph = onnx.load(str(path))
    module = to_torch(graph, source=str(path))
    x = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    target = torch.randint(0, 2, (2, 32, 32), generator=torch.Generator().manual_seed(0))
    before = module(x).detach()
    optimizer = torch.optim.SGD(module.parameters(), lr=0.5)
    module.train()
    for _ in range(3):
        optimizer.zero_grad()
        torch.nn.functional.cross_entropy(module(x), target).backward()
        optimizer.step()
    module.eval()
    after = module(x).detach()
    assert (after - before).abs().max() > 1e-3

    again = to_torch(graph, source=str(path))
    assert list(again.state_dict()) == list(module.state_dict())
    again.load_state_dict(module.state_dict())
    torch.testing.assert_close(again(x), after)
    assert (again(x) - before).abs().max() > 1e-3


def _graph_with(op_type: str, opset: int, **attributes: object) -> onnx.ModelProto:
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 4, 4])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    pads = helper.make_tensor("pads", TensorProto.INT64, [8], [0, 0, 1, 1, 0, 0, 1, 1])
    node = helper.make_node(op_type, ["x", "pads"], ["y"], name="the_node", **attributes)
    graph = helper.make_graph([node], "g", [x], [y], initializer=[pads])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])


def test_an_op_without_converter_is_one_checkpoint_error_with_an_opset_to_export_with() -> None:
    with pytest.raises(CheckpointError) as caught:
        to_torch(_graph_with("Pad", 19, mode="wrap"), source="robot.onnx")
    message = caught.value.message
    for part in ("robot.onnx", "Pad", "version 19", "opset 19", "the_node"):
        assert part in message
    assert caught.value.hint is not None and "opset_version=17" in caught.value.hint


def test_an_op_at_no_opset_names_no_opset(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError) as caught:
        to_torch(_graph_with("CenterCropPad", 18), source="robot.onnx")
    assert "CenterCropPad" in caught.value.message
    assert caught.value.hint is not None and "opset_version" not in caught.value.hint
