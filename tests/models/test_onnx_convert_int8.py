"""Quantised ONNX graphs (QDQ and dynamic INT8) convert to their fake-quantised float stand-in."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("onnx2torch")
pytest.importorskip("onnxruntime")

import onnx
from onnx_exports import export, run_onnxruntime, tiny_model
from onnxruntime.quantization import (
    CalibrationDataReader,
    QuantFormat,
    quantize_dynamic,
    quantize_static,
)

from robustseg.models.onnx.quantized_ops import is_quantized
from robustseg.models.onnx.to_torch import to_torch

CASES = [
    pytest.param("segformer", 17, "dynamic", id="segformer-dynamic"),
    pytest.param("segformer", 17, "qdq", id="segformer-qdq", marks=pytest.mark.slow),
    pytest.param("segformer", 17, "qdq-per-channel", id="segformer-qdq-pc", marks=pytest.mark.slow),
    pytest.param("deeplabv3", 16, "dynamic", id="deeplabv3-dynamic", marks=pytest.mark.slow),
    pytest.param("deeplabv3", 16, "qdq", id="deeplabv3-qdq", marks=pytest.mark.slow),
    pytest.param("deeplabv3", 16, "qdq-per-channel", id="deeplabv3-qdq-pc", marks=pytest.mark.slow),
]


class _Calibration(CalibrationDataReader):
    """Four random 32 px images as onnxruntime's calibration data."""

    def __init__(self) -> None:
        rng = np.random.default_rng(0)
        self.batches = iter(
            [{"images": rng.random((1, 3, 32, 32), dtype=np.float32)} for _ in range(4)]
        )

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self.batches, None)


def _quantise(float_path: Path, kind: str) -> Path:
    path = float_path.with_name(f"{kind}.onnx")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if kind == "dynamic":
            quantize_dynamic(str(float_path), str(path))
        else:
            quantize_static(
                str(float_path), str(path), _Calibration(), quant_format=QuantFormat.QDQ,
                per_channel=kind == "qdq-per-channel",
            )  # fmt: skip
    return path


def _input_gradient(module: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    x = x.clone().requires_grad_(True)
    logits = module(x)
    weights = torch.randn(logits.shape, generator=torch.Generator().manual_seed(2))
    (logits * weights).sum().backward()
    assert x.grad is not None
    return x.grad


@pytest.mark.parametrize(("arch", "opset", "kind"), CASES)
def test_quantised_graph_converts_to_a_close_stand_in_with_float_gradients(
    arch: str, opset: int, kind: str, tmp_path: Path
) -> None:
    float_path = export(tiny_model(arch), tmp_path / "float.onnx", opset=opset, dynamo=False)
    path = _quantise(float_path, kind)
    graph = onnx.load(str(path))
    assert is_quantized(graph) and not is_quantized(onnx.load(str(float_path)))
    module = to_torch(graph, source=str(path))
    x = torch.rand(2, 3, 64, 48, generator=torch.Generator().manual_seed(3))
    logits, expected = module(x).detach(), run_onnxruntime(path, x)
    assert (logits.argmax(1) == expected.argmax(1)).float().mean() > 0.97
    assert (logits - expected).abs().max() < 2e-2
    grad = _input_gradient(module, x)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    # Straight through: the gradient points where the float graph's does.
    float_grad = _input_gradient(to_torch(onnx.load(str(float_path)), source="float"), x)
    assert torch.nn.functional.cosine_similarity(grad.flatten(), float_grad.flatten(), dim=0) > 0.5
    assert any(p.requires_grad for p in module.parameters())
