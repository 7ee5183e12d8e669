"""``quantize_onnx``: INT8 dynamic and static files of a tiny SegFormer and a tiny smp Unet
run on onnxruntime, keep the float file's metadata, and report their agreement with it;
static calibration images go in the file's own input convention."""

from __future__ import annotations

import json
from pathlib import Path

import onnx
import pytest
import torch

from robustseg.errors import ConfigError
from robustseg.export import export_onnx, quantize_onnx
from robustseg.export.parity import run_file
from robustseg.models.build import build_model
from robustseg.registry import DATASETS

DATA = {"image_size": 32, "num_items": 4}


@pytest.fixture(scope="module")
def float_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("float")
    segformer = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    unet = build_model(
        "smp", arch="Unet", encoder_name="resnet18", encoder_weights=None, encoder_depth=3,
        decoder_channels=(32, 16, 8), num_classes=2, seed=0,
    )  # fmt: skip
    export_onnx(segformer, folder / "segformer.onnx", image_size=32, value_range="0-255",
                channels="bgr", layout="nhwc")  # fmt: skip
    export_onnx(unet, folder / "unet.onnx", image_size=32)
    return {"segformer": folder / "segformer.onnx", "unet": folder / "unet.onnx"}


@pytest.mark.parametrize("name", ["segformer", "unet"])
@pytest.mark.parametrize("mode", ["dynamic", "static"])
def test_int8_files_run_and_report_agreement(
    float_files: dict[str, Path], tmp_path: Path, name: str, mode: str
) -> None:
    data = DATASETS.create("synthetic-indoor", split="train", **DATA)
    out = tmp_path / f"{name}.int8.onnx"
    report = quantize_onnx(float_files[name], out, mode=mode, calibration=data)
    assert 0.5 < report.parity.argmax_agreement <= 1.0
    assert report.parity.tolerance is None and report.parity.passed
    assert report.num_calibration == (4 if mode == "static" else 0)
    props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    expected = {"mode": mode, "format": "qdq" if mode == "static" else None}
    assert json.loads(props["robustseg.quantization"]) == expected
    float_props = {p.key: p.value for p in onnx.load(str(float_files[name])).metadata_props}
    assert {k: props[k] for k in float_props} == float_props
    quantised = {n.op_type for n in onnx.load(str(out)).graph.node}
    assert quantised & {"DynamicQuantizeLinear", "QuantizeLinear", "MatMulInteger", "ConvInteger"}
    shape = (1, 40, 56, 3) if name == "segformer" else (1, 3, 40, 56)
    (logits,) = run_file(out, [torch.rand(shape).numpy() * (255 if name == "segformer" else 1)])
    assert logits.shape == (1, 2, 40, 56)
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]  # nothing else left


def test_static_takes_an_iterable_of_batches(float_files: dict[str, Path], tmp_path: Path) -> None:
    batches = [
        torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(i)) for i in range(3)
    ]
    report = quantize_onnx(
        float_files["unet"], tmp_path / "u8.onnx", mode="static", calibration=batches,
        num_calibration=5,
    )  # fmt: skip
    assert report.num_calibration == 5


def test_static_without_calibration_is_refused(
    float_files: dict[str, Path], tmp_path: Path
) -> None:
    with pytest.raises(ConfigError, match="`calibration`"):
        quantize_onnx(float_files["unet"], tmp_path / "u8.onnx", mode="static")
    with pytest.raises(ConfigError, match="`mode`"):
        quantize_onnx(float_files["unet"], tmp_path / "u8.onnx", mode="int4")
    assert list(tmp_path.iterdir()) == []
