"""INT8 quantisation of an exported file with onnxruntime, and how far it moved the logits.

``dynamic`` (:func:`onnxruntime.quantization.quantize_dynamic`) stores the weights as INT8
and quantises activations on the fly: it needs no data. ``static``
(:func:`onnxruntime.quantization.quantize_static`) also fixes the activations' ranges from
calibration images, a :class:`~robustseg.datasets.SegDataset` or an iterable of 0-1 RGB
``[B, 3, H, W]`` batches, converted to the file's input convention (its metadata, see
:class:`~robustseg.models.onnx.convention.InputConvention`) and resized to a static
input's size. The graph is first prepared with onnxruntime's ``quant_pre_process`` (shape
inference and graph optimisation, what onnxruntime recommends before quantising); a file it
cannot prepare is quantised as it is, and the report says which.

The INT8 file differs from the float one by design, so nothing is refused: the report
records the largest logit difference and the argmax agreement against the float file, on
the calibration images (or a seeded probe batch without them). The file keeps the float
file's metadata and adds ``robustseg.quantization`` (``{"mode", "format"}``); it is written
atomically.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from robustseg._atomic import atomic_write, json_text
from robustseg._digest import file_sha256
from robustseg.datasets.base import SegDataset
from robustseg.errors import ConfigError, ExportError, RobustSegError
from robustseg.export.metadata import QUANTIZATION_KEY, read_props, set_props
from robustseg.export.parity import Parity, compare, run_file
from robustseg.models.onnx.convention import InputConvention
from robustseg.models.onnx.dependencies import require
from robustseg.validation import check_int, parse_bool

__all__ = ["MODES", "QuantizeReport", "quantize_onnx"]

#: The quantisation modes.
MODES = ("dynamic", "static")
_FORMATS = ("qdq", "qoperator")
_PROBE_SIZE = (64, 64)
_PARITY_BATCHES = 4


@dataclass(frozen=True)
class QuantizeReport:
    """What :func:`quantize_onnx` wrote.

    Attributes:
        path: the INT8 file.
        sha256: its SHA-256.
        source: the float file.
        mode: ``dynamic`` or ``static``.
        quant_format: ``qdq`` or ``qoperator`` (``None`` for dynamic).
        per_channel: weights quantised per output channel.
        preprocessed: whether ``quant_pre_process`` prepared the graph.
        num_calibration: calibration images used (0 for dynamic).
        parity: logits against the float file (no tolerance: nothing is refused).
        seconds: how long it took.
    """

    path: Path
    sha256: str
    source: Path
    mode: str
    quant_format: str | None
    per_channel: bool
    preprocessed: bool
    num_calibration: int
    parity: Parity
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict."""
        return {
            "path": self.path.as_posix(),
            "sha256": self.sha256,
            "source": self.source.as_posix(),
            "mode": self.mode,
            "quant_format": self.quant_format,
            "per_channel": self.per_channel,
            "preprocessed": self.preprocessed,
            "num_calibration": self.num_calibration,
            "parity": self.parity.to_dict(),
            "seconds": self.seconds,
        }

    def lines(self) -> list[str]:
        """The report as lines to print."""
        kind = self.mode + (f" ({self.quant_format})" if self.quant_format else "")
        calibrated = f", {self.num_calibration} calibration images" if self.num_calibration else ""
        return [
            f"wrote {self.path} (INT8 {kind}{calibrated}, {self.seconds:.1f} s)",
            f"  sha256 {self.sha256}",
            f"  parity vs float {self.source.name}: {self.parity.describe()}",
        ]


def _image_batches(calibration: Any, limit: int) -> list[torch.Tensor]:
    """Up to ``limit`` 0-1 RGB images of ``calibration``, as ``[B, 3, H, W]`` batches."""
    if isinstance(calibration, SegDataset):
        count = min(limit, len(calibration))
        return [calibration[i][0].unsqueeze(0).float() for i in range(count)]
    batches, total = [], 0
    for batch in calibration:
        images = torch.as_tensor(batch).float()
        if images.ndim != 4 or images.shape[1] != 3:
            raise ConfigError(
                "Expected `calibration` batches of 0-1 RGB images [B, 3, H, W], but got one "
                f"of shape {list(images.shape)}"
            )
        batches.append(images[: limit - total])
        total += len(batches[-1])
        if total >= limit:
            break
    return batches


def _static_size(path: Path, convention: InputConvention) -> tuple[int, int] | None:
    """The height and width of the file's input when they are fixed (``None``: free)."""
    onnx = require("onnx")
    dims = onnx.load(os.fspath(path), load_external_data=False).graph.input[0].type
    shape = dims.tensor_type.shape.dim
    values = [
        shape[a].dim_value if shape[a].HasField("dim_value") else 0 for a in convention.size_axes()
    ]
    return (values[0], values[1]) if all(values) else None


def _in_convention(
    batches: list[torch.Tensor], convention: InputConvention, size: tuple[int, int] | None
) -> list[np.ndarray]:
    """The batches as the file takes them: resized to a static input's size, converted."""
    out = []
    for images in batches:
        if size is not None and tuple(images.shape[-2:]) != size:
            images = F.interpolate(images, size=size, mode="bilinear", align_corners=False)
        out.append(convention.to_graph(images.clamp(0, 1)).contiguous().numpy().astype(np.float32))
    return out


def _reader(name: str, inputs: list[np.ndarray]) -> Any:
    """An onnxruntime ``CalibrationDataReader`` over ``inputs``, fed as the input ``name``."""
    quantization = require("onnxruntime.quantization")

    class _Batches(quantization.CalibrationDataReader):  # type: ignore[name-defined]
        def __init__(self) -> None:
            self._items: Iterator[np.ndarray] = iter(inputs)

        def get_next(self) -> dict[str, np.ndarray] | None:
            batch = next(self._items, None)
            return None if batch is None else {name: batch}

    return _Batches()


def _preprocess(src: Path, folder: Path) -> tuple[Path, bool]:
    """``src`` prepared by ``quant_pre_process`` in ``folder``, or ``src`` when it fails."""
    shape_inference = require("onnxruntime.quantization.shape_inference")
    prepared = folder / "prepared.onnx"
    try:
        shape_inference.quant_pre_process(os.fspath(src), os.fspath(prepared))
    except Exception:  # onnxruntime's own errors: quantising the graph as it is still works
        return src, False
    return prepared, True


def _check(mode: str, quant_format: str, calibration: Any, num_calibration: int) -> None:
    for argument, value, choices in (
        ("mode", mode, MODES),
        ("quant_format", quant_format, _FORMATS),
    ):
        if value not in choices:
            raise ConfigError(
                f"Expected `{argument}` to be one of {', '.join(choices)}, but got {value!r}"
            )
    check_int("num_calibration", num_calibration, minimum=1)
    if mode == "static" and calibration is None:
        raise ConfigError(
            "Expected `calibration` images for mode='static', but got none",
            hint="pass a dataset (--calibration NAME[:split]) or use mode='dynamic'",
        )


def _quantize(mode: str, source: Path, tmp: Path, reader: Any, settings: dict[str, Any]) -> None:
    quantization = require("onnxruntime.quantization")
    weights = quantization.QuantType.QInt8
    try:
        if mode == "dynamic":
            quantization.quantize_dynamic(
                os.fspath(source), os.fspath(tmp), per_channel=settings["per_channel"],
                weight_type=weights,
            )  # fmt: skip
        else:
            quant_format = {"qdq": quantization.QuantFormat.QDQ}.get(
                settings["quant_format"], quantization.QuantFormat.QOperator
            )
            quantization.quantize_static(
                os.fspath(source), os.fspath(tmp), reader, quant_format=quant_format,
                per_channel=settings["per_channel"], weight_type=weights,
                activation_type=quantization.QuantType.QInt8 if quant_format
                == quantization.QuantFormat.QDQ else quantization.QuantType.QUInt8,
            )  # fmt: skip
    except Exception as exc:  # onnxruntime raises many types; its message is the news
        raise ExportError(
            f"onnxruntime could not quantise '{settings['src']}' ({mode}): "
            f"{type(exc).__name__}: {exc}"
        ) from exc


def _probe(size: tuple[int, int] | None) -> list[torch.Tensor]:
    generator = torch.Generator().manual_seed(0)
    height, width = size or _PROBE_SIZE
    return [torch.rand(2, 3, height, width, generator=generator)]


def quantize_onnx(
    src: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    mode: str = "dynamic",
    calibration: SegDataset | Iterable[Any] | None = None,
    num_calibration: int = 32,
    per_channel: bool = False,
    quant_format: str = "qdq",
) -> QuantizeReport:
    """Write an INT8 copy of the exported file ``src`` to ``out``, with a parity report.

    Args:
        src: a float ONNX file written by :func:`~robustseg.export.export_onnx` (another
            file works too; it is taken as 0-1 RGB NCHW unless its metadata says otherwise).
        out: the INT8 file to write.
        mode: ``"dynamic"`` (no data needed) or ``"static"`` (calibrated activations).
        calibration: a SegDataset or an iterable of 0-1 RGB ``[B, 3, H, W]`` batches;
            needed for ``static``; with ``dynamic`` only used for the parity report.
        num_calibration: how many calibration images to use at most.
        per_channel: quantise weights per output channel.
        quant_format: ``"qdq"`` (QuantizeLinear/DequantizeLinear pairs) or
            ``"qoperator"`` (quantised operators); static only.

    Returns:
        The :class:`QuantizeReport`.

    Raises:
        ConfigError: a bad argument, or ``static`` without calibration images.
        CheckpointError: ``src`` is missing or not an ONNX file onnxruntime runs.
        ExportError: onnxruntime cannot quantise it.
        MissingDependencyError: onnx or onnxruntime is not installed.
    """
    _check(mode, quant_format, calibration, num_calibration)
    per_channel = parse_bool("per_channel", per_channel)
    source, t0 = Path(src), time.perf_counter()
    props = read_props(source)
    convention = InputConvention.from_metadata(props, source=f"ONNX file '{source}'")
    size = _static_size(source, convention)
    images = _image_batches(calibration, num_calibration) if calibration is not None else []
    inputs = _in_convention(images or _probe(size), convention, size)
    float_logits = run_file(source, inputs[:_PARITY_BATCHES] if not images else inputs)
    fmt = quant_format if mode == "static" else None
    settings = {"per_channel": per_channel, "quant_format": quant_format, "src": source}
    props = {**props, QUANTIZATION_KEY: json_text({"mode": mode, "format": fmt})}
    preprocessed = _write_int8(source, Path(out), mode, inputs, props, settings)
    compared = inputs[: len(float_logits)]
    got = run_file(out, compared)
    parity = compare(got, float_logits, [c.shape for c in compared], tolerance=None)
    return QuantizeReport(
        path=Path(out), sha256=file_sha256(out), source=source, mode=mode, quant_format=fmt,
        per_channel=per_channel, preprocessed=preprocessed,
        num_calibration=sum(len(i) for i in images) if mode == "static" else 0,
        parity=parity, seconds=time.perf_counter() - t0,
    )  # fmt: skip


def _write_int8(
    source: Path,
    out: Path,
    mode: str,
    inputs: list[np.ndarray],
    props: dict[str, str],
    settings: dict[str, Any],
) -> bool:
    """Quantise ``source`` into ``out`` atomically; whether ``quant_pre_process`` prepared it."""
    onnx = require("onnx")
    try:  # the preprocessed graph lies beside ``out`` until the INT8 file is in place
        out.parent.mkdir(parents=True, exist_ok=True)
        scratch = tempfile.TemporaryDirectory(prefix=".quantize.", dir=out.parent)
    except OSError as exc:
        raise RobustSegError(
            f"Cannot write the INT8 file '{out}': {exc.strerror or exc}",
            hint="give an output path in a writable directory",
        ) from None
    with scratch as folder:
        prepared, preprocessed = _preprocess(source, Path(folder))
        reader = _reader(_input_name(prepared), inputs) if mode == "static" else None

        def write(tmp: Path) -> None:
            _quantize(mode, prepared, tmp, reader, settings)
            graph = onnx.load(os.fspath(tmp))
            set_props(graph, props)
            onnx.save(graph, os.fspath(tmp))

        atomic_write(out, write)
    return preprocessed


def _input_name(path: Path) -> str:
    onnx = require("onnx")
    return str(onnx.load(os.fspath(path), load_external_data=False).graph.input[0].name)
