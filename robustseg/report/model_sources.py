"""Where a model's gradients and scores come from, as the reports list it per ``onnx`` entry.

A training record of a model that describes itself (the ``onnx`` entry) carries its
``describe()`` as ``model_info``: the file and its digest, whether it is INT8, the float file
named for the gradients, ``score_with`` and the parity check against onnxruntime. The
report's run section (report.html) and matrix.md's introduction show one line per such
model: the file, the gradient source (the converted graph, the dequantised INT8 stand-in of
it, or the named float file), what scores it (onnxruntime or torch) and the parity numbers.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from robustseg.rundir.results import BenchResults

__all__ = ["gradient_source", "model_sources", "source_line"]


def gradient_source(info: Mapping[str, Any]) -> str:
    """Which graph gives the gradients: a named float file, the INT8 file's dequantised
    stand-in, or the converted graph itself."""
    if info.get("gradient_source"):
        return f"the float file {Path(str(info['gradient_source'])).name}"
    if info.get("quantized"):
        return "the dequantised INT8 stand-in of the file"
    return "the converted graph"


def _parity(parity: Mapping[str, Any] | None) -> str:
    if not parity:
        return "parity not recorded"
    diff, agree = parity.get("max_abs_logit_diff"), parity.get("argmax_agreement")
    text = "parity vs onnxruntime:"
    if isinstance(diff, (int, float)):
        text += f" max |logit diff| {diff:.2g}"
    if isinstance(agree, (int, float)):
        text += f", argmax agreement {agree:.4f}"
    return text


def source_line(info: Mapping[str, Any]) -> str:
    """One line of a model's ``model_info``: file, gradient source, scorer, parity."""
    digest = str(info.get("sha256") or "")[:12]
    file = Path(str(info.get("path", "?"))).name + (f" (sha256 {digest})" if digest else "")
    scored = info.get("score_with") or "torch"
    return (
        f"{file}; gradients from {gradient_source(info)}; scored with {scored}; "
        f"{_parity(info.get('parity'))}"
    )


def model_sources(results: BenchResults) -> list[tuple[str, str]]:
    """``(model, line)`` per model whose trainings carry a ``model_info`` (the first one's:
    every defense of a model trains from the same file)."""
    rows: dict[str, str] = {}
    for training in results.trainings:
        if training.model_info and training.model not in rows:
            rows[training.model] = source_line(training.model_info)
    return list(rows.items())
