"""``export_onnx``: the file's onnxruntime logits are the SegModel's for inputs in each input
convention, dynamic axes run at other sizes, the metadata is written, and a refused export
leaves nothing behind (an existing file unchanged)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from torch import nn

from robustseg.errors import ConfigError, ExportError
from robustseg.export import export_onnx
from robustseg.export.parity import run_file
from robustseg.models.base import SegModel
from robustseg.models.build import build_model
from robustseg.models.onnx.convention import InputConvention


def _segformer() -> nn.Module:
    return build_model("segformer", variant="tiny", num_classes=2, seed=0).eval()


def _unet() -> nn.Module:
    return build_model(
        "smp", arch="Unet", encoder_name="resnet18", encoder_weights=None, encoder_depth=3,
        decoder_channels=(32, 16, 8), num_classes=2, seed=0,
    ).eval()  # fmt: skip


def _max_diff(path: Path, model: nn.Module, convention: InputConvention, shape: tuple) -> float:
    """The largest logit difference of the file and the model on one seeded batch."""
    images = torch.rand(*shape, generator=torch.Generator().manual_seed(1))
    robot = convention.to_graph(images).contiguous().numpy()
    (got,) = run_file(path, [robot])
    with torch.no_grad():
        expected = model(images).numpy()
    assert got.shape == expected.shape
    return float(np.abs(got - expected).max())


@pytest.mark.parametrize(
    "value_range,channels,layout",
    [
        ("0-1", "rgb", "nchw"),
        ("0-255", "bgr", "nhwc"),
        ("0-255", "rgb", "nchw"),
        ("0-1", "bgr", "nhwc"),
    ],
)
def test_segformer_logits_match_in_each_convention(
    tmp_path: Path, value_range: str, channels: str, layout: str
) -> None:
    model = _segformer()
    out = tmp_path / "model.onnx"
    report = export_onnx(
        model, out, image_size=(32, 32), value_range=value_range, channels=channels, layout=layout
    )
    convention = InputConvention(value_range, channels, layout)
    assert report.parity is not None and report.parity.max_abs_diff <= 1e-4
    assert report.parity.argmax_agreement == 1.0
    assert _max_diff(out, model, convention, (3, 3, 48, 64)) <= 1e-4  # another batch and size
    props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert props["robustseg.input_range"] == value_range
    assert props["robustseg.channels"] == channels and props["robustseg.layout"] == layout


def test_smp_unet_exports_with_dynamic_size(tmp_path: Path) -> None:
    model = _unet()
    out = tmp_path / "unet.onnx"
    report = export_onnx(model, out, image_size=(32, 32))
    assert report.dynamic_axes["images"] == {0: "batch", 2: "height", 3: "width"}
    assert _max_diff(out, model, InputConvention(), (1, 3, 64, 96)) <= 1e-4


def test_a_static_shape_export_fixes_the_input_and_records_its_source(tmp_path: Path) -> None:
    out = tmp_path / "static.onnx"
    source = {"checkpoint": "runs/a/best.safetensors", "sha256": "ab" * 32}
    report = export_onnx(
        _segformer(), out, image_size=(32, 48), dynamic=False, layout="nhwc",
        class_names=["obstacle", "free"], source=source,
    )  # fmt: skip
    graph = onnx.load(str(out))
    dims = graph.graph.input[0].type.tensor_type.shape.dim
    assert [d.dim_value for d in dims] == [2, 32, 48, 3]
    assert report.dynamic_axes == {}
    props = {p.key: p.value for p in graph.metadata_props}
    assert json.loads(props["robustseg.mean"]) == [0, 0, 0]
    assert json.loads(props["robustseg.std"]) == [1, 1, 1]
    assert props["robustseg.num_classes"] == "2"
    assert json.loads(props["robustseg.class_names"]) == ["obstacle", "free"]
    assert json.loads(props["robustseg.source"]) == source
    assert json.loads(props["robustseg.model_spec"])["name"] == "segformer"
    assert report.sha256 and len(report.sha256) == 64


class _Noisy(SegModel):
    """Adds fresh noise to its logits: onnxruntime's draws are not torch's."""

    def __init__(self) -> None:
        super().__init__(2)
        self.head = nn.Conv2d(3, 2, 1)

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        logits = self.head(x_normalized)
        return logits + torch.rand_like(logits)


def test_a_failed_parity_check_refuses_and_keeps_the_old_file(tmp_path: Path) -> None:
    out = tmp_path / "model.onnx"
    out.write_bytes(b"the previous export")
    with pytest.raises(ExportError, match=r"max \|logit diff\| .* \(tolerance 0\.0001\).*nothing"):
        export_onnx(_Noisy(), out, image_size=32)
    assert out.read_bytes() == b"the previous export"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx"]  # no temporary file


def test_without_an_old_file_a_refused_export_leaves_nothing(tmp_path: Path) -> None:
    with pytest.raises(ExportError):
        export_onnx(_Noisy(), tmp_path / "model.onnx", image_size=32)
    assert list(tmp_path.iterdir()) == []


def test_bad_arguments_are_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="`value_range`"):
        export_onnx(_segformer(), tmp_path / "m.onnx", value_range="0-256")
    with pytest.raises(ConfigError, match="`exporter`"):
        export_onnx(_segformer(), tmp_path / "m.onnx", exporter="jit")
    assert list(tmp_path.iterdir()) == []
