"""Deploying a model: ONNX export (:func:`export_onnx`) and INT8 quantisation
(:func:`quantize_onnx`).

An exported file takes a robot's images in its own convention (0-255 or 0-1, RGB or BGR,
NCHW or NHWC; :class:`robustseg.models.onnx.convention.InputConvention`, which the ``onnx``
model entry reads back) with the model's normalisation and class
map inside, records where it came from in its metadata (:mod:`robustseg.export.metadata`),
and is checked against the torch model on onnxruntime before it is written
(:mod:`robustseg.export.parity`). onnx and onnxruntime are imported when a function is
called (``pip install "robustseg[onnx]"``).
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "ExportReport",
    "InputConvention",
    "QuantizeReport",
    "export_checkpoint",
    "export_onnx",
    "quantize_onnx",
]

_LAZY = {
    "ExportReport": "robustseg.export.onnx_export",
    "export_onnx": "robustseg.export.onnx_export",
    "export_checkpoint": "robustseg.export.checkpoint_export",
    "InputConvention": "robustseg.models.onnx.convention",
    "QuantizeReport": "robustseg.export.quantize",
    "quantize_onnx": "robustseg.export.quantize",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'robustseg.export' has no attribute {name!r}")
