"""An ``onnx`` entry's converted module (e.g. fine-tuned by the bench) exports to ONNX again."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import torch
from torch import nn

pytest.importorskip("onnx2torch")
pytest.importorskip("onnxruntime")

from robustseg.export import export_onnx
from robustseg.models.build import build_model
from robustseg.models.onnx.entry import from_onnx

DYNAMIC = {0: "batch", 2: "height", 3: "width"}


class _Logits(nn.Module):
    """The transformers network inside a SegFormer, as a team exports it."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.net(pixel_values=pixel_values).logits  # type: ignore[no-any-return]


def _segformer_file(folder: Path) -> Path:
    """A tiny SegFormer's network exported as a team would (opset 17: LayerNormalization,
    Reshape and Resize of sizes computed from the input's shape; logits at 1/4 size)."""
    model = _Logits(build_model("segformer", variant="tiny", num_classes=2, seed=0).net).eval()
    path = folder / "team.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model, (torch.rand(1, 3, 32, 32),), str(path), dynamo=False, opset_version=17,
            input_names=["image"], output_names=["logits"],
            dynamic_axes={"image": DYNAMIC, "logits": DYNAMIC},
        )  # fmt: skip
    return path


def test_a_converted_segformer_with_layer_norms_exports_with_dynamic_axes(tmp_path: Path) -> None:
    model = from_onnx(str(_segformer_file(tmp_path)), num_classes=2)
    report = export_onnx(model, tmp_path / "again.onnx", image_size=(32, 32))
    assert report.parity is not None
    assert report.parity.max_abs_diff <= 1e-4  # the probe includes another batch and size
    assert report.parity.argmax_agreement == 1.0


def test_a_reexported_file_adds_no_normalisation_of_its_own(tmp_path: Path) -> None:
    """The entry takes images in [0, 1] as they are: the image input of the export feeds
    the file's own first op, not a no-op Sub / Div in front of it."""
    import onnx

    def image_users(path: Path) -> list[str]:
        graph = onnx.load(str(path)).graph
        return sorted(n.op_type for n in graph.node if graph.input[0].name in n.input)

    source = _segformer_file(tmp_path)
    export_onnx(from_onnx(str(source), num_classes=2), tmp_path / "again.onnx", image_size=(32, 32))
    assert image_users(source) == ["Conv"]  # the patch embedding
    assert "Sub" not in image_users(tmp_path / "again.onnx")
    assert "Conv" in image_users(tmp_path / "again.onnx")
