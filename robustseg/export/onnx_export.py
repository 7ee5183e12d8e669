"""Export a segmentation model to an ONNX file that takes a robot's images as they come.

The graph is a :class:`~robustseg.export.wrapper.DeployedModel`: the declared input
convention (0-255 or 0-1, RGB or BGR, NCHW or NHWC) is converted to robustseg's 0-1 RGB
NCHW, then the model's forward runs with its normalisation and class map, so the file needs
no preprocessing but the camera's. Its input is ``images``, its output ``logits``
``[B, num_classes, H, W]``; with ``dynamic`` the batch, height and width are free.

Before the file is in place its logits are checked against the torch model's on a seeded
probe batch (and, with dynamic axes, on a second batch of another size and batch size):
the export is written to a temporary file beside ``out``, run on onnxruntime, and renamed
into place only when the largest logit difference is within ``tolerance``
(:func:`robustseg._atomic.atomic_write`): a refused export leaves nothing behind.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from robustseg.models.build import build_model
    >>> model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    >>> out = Path(tempfile.mkdtemp()) / "tiny.onnx"
    >>> report = export_onnx(model, out, image_size=(32, 32), value_range="0-255")
    >>> report.parity.passed, report.path == out
    (True, True)
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from robustseg._atomic import atomic_write
from robustseg._digest import file_sha256
from robustseg._modes import eval_mode
from robustseg.errors import CheckpointError, ConfigError, ExportError
from robustseg.export.metadata import export_props, set_props
from robustseg.export.parity import Parity, compare, run_file
from robustseg.export.wrapper import DeployedModel
from robustseg.models.base import unchecked_inputs
from robustseg.models.build import model_spec
from robustseg.models.onnx.convention import InputConvention
from robustseg.models.onnx.dependencies import require
from robustseg.validation import check_int, check_nonnegative_float

__all__ = ["EXPORTERS", "INPUT_NAME", "OUTPUT_NAME", "ExportReport", "export_onnx"]

#: The exporters: torch's TorchScript-based one and its torch.export-based one.
EXPORTERS = ("legacy", "dynamo")
INPUT_NAME = "images"
OUTPUT_NAME = "logits"
_PROBE_SEED = 0
_PROBE_BATCH = 2


@dataclass(frozen=True)
class ExportReport:
    """What :func:`export_onnx` wrote.

    Attributes:
        path: the ONNX file.
        sha256: its SHA-256.
        opset: the ONNX opset.
        exporter: ``legacy`` or ``dynamo``.
        dynamic_axes: the free axes of the input and output (axis -> name); empty: static.
        convention: the input convention.
        parity: the check against the torch model (``None`` when it was skipped).
        seconds: how long exporting and checking took.
        source: the checkpoint the model came from and its SHA-256 (both ``None`` without).
    """

    path: Path
    sha256: str
    opset: int
    exporter: str
    dynamic_axes: dict[str, dict[int, str]]
    convention: InputConvention
    parity: Parity | None
    seconds: float
    source: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (the path as given)."""
        return {
            "path": self.path.as_posix(),
            "sha256": self.sha256,
            "opset": self.opset,
            "exporter": self.exporter,
            "dynamic_axes": {
                k: {str(a): n for a, n in v.items()} for k, v in self.dynamic_axes.items()
            },
            "convention": self.convention.metadata(),
            "parity": None if self.parity is None else self.parity.to_dict(),
            "seconds": self.seconds,
            "source": dict(self.source),
        }

    def lines(self) -> list[str]:
        """The report as lines to print."""
        axes = ", ".join(f"{k}: {sorted(v.values())}" for k, v in self.dynamic_axes.items())
        c = self.convention
        return [
            f"wrote {self.path} (opset {self.opset}, {self.exporter} exporter, "
            f"{self.seconds:.1f} s)",
            f"  sha256 {self.sha256}",
            f"  input {INPUT_NAME}: {c.value_range} {c.channels} {c.layout}; dynamic axes: "
            f"{axes or 'none (static shape)'}",
            f"  parity vs torch: {self.parity.describe() if self.parity else 'not checked'}",
        ]


def _axes(convention: InputConvention, dynamic: bool) -> dict[str, dict[int, str]]:
    if not dynamic:
        return {}
    h_axis, w_axis = convention.size_axes()
    return {
        INPUT_NAME: {0: "batch", h_axis: "height", w_axis: "width"},
        OUTPUT_NAME: {0: "batch", 2: "height", 3: "width"},
    }


def _probes(image_size: tuple[int, int], dynamic: bool) -> list[torch.Tensor]:
    """Seeded 0-1 RGB NCHW probe batches: the probe size, and with dynamic axes a second
    batch of another batch size and size (larger by 32 and 64 pixels, so stride-32
    networks still fit)."""
    generator = torch.Generator().manual_seed(_PROBE_SEED)
    height, width = image_size
    shapes = [(_PROBE_BATCH, height, width)]
    if dynamic:
        shapes.append((1, height + 32, width + 64))
    return [torch.rand(b, 3, h, w, generator=generator) for b, h, w in shapes]


def _size(image_size: int | Sequence[int]) -> tuple[int, int]:
    sizes = [image_size, image_size] if isinstance(image_size, int) else list(image_size)
    if len(sizes) != 2:
        raise ConfigError(f"Expected `image_size` as (height, width), but got {image_size!r}")
    height, width = (check_int("image_size", s, minimum=1) for s in sizes)
    return height, width


def _check_choice(argument: str, value: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ConfigError(
            f"Expected `{argument}` to be one of {', '.join(choices)}, but got {value!r}"
        )
    return value


def _trace(
    deployed: nn.Module, example: torch.Tensor, tmp: Path, opset: int, exporter: str, axes: Any
) -> None:
    """Write the graph of ``deployed`` on ``example`` to ``tmp`` with torch's exporter."""
    names: dict[str, Any] = {
        "input_names": [INPUT_NAME],
        "output_names": [OUTPUT_NAME],
        "opset_version": opset,
    }
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the exporters' tracer and deprecation warnings
        if exporter == "legacy":
            torch.onnx.export(
                deployed,
                (example,),
                os.fspath(tmp),
                dynamo=False,
                dynamic_axes=axes or None,
                **names,
            )
            return
        shapes = ({a: torch.export.Dim.AUTO for a in axes[INPUT_NAME]},) if axes else None
        program = torch.onnx.export(
            deployed, (example,), dynamo=True, dynamic_shapes=shapes, verbose=False, **names
        )
        if program is None:  # only without an f= does it return the program; never here
            raise ExportError("torch's dynamo ONNX exporter returned no program")
        program.save(os.fspath(tmp))


def _name_axes(graph: Any, axes: Mapping[str, Mapping[int, str]]) -> None:
    """Name the free axes of the graph's input and output (the dynamo exporter numbers them)."""
    for value in [*graph.graph.input[:1], *graph.graph.output[:1]]:
        dims = value.type.tensor_type.shape.dim
        for axis, name in axes.get(
            INPUT_NAME if value in graph.graph.input else OUTPUT_NAME, {}
        ).items():
            if axis < len(dims) and not dims[axis].HasField("dim_value"):
                dims[axis].dim_param = name


def _reference(model: nn.Module, probes: list[torch.Tensor]) -> list[np.ndarray]:
    with torch.no_grad():
        return [model(p.to(_device(model))).float().cpu().numpy() for p in probes]


def _refuse(parity: Parity, out: Path) -> ExportError:
    return ExportError(
        f"The ONNX export for '{out}' does not compute the model's logits: {parity.describe()}; "
        "nothing was written",
        hint="try the other --exporter or another --opset, or raise --tolerance if the "
        "difference is expected (e.g. a nondeterministic model)",
    )


def export_onnx(
    model: nn.Module,
    out: str | os.PathLike[str],
    *,
    opset: int = 17,
    dynamic: bool = True,
    value_range: str = "0-1",
    channels: str = "rgb",
    layout: str = "nchw",
    image_size: int | Sequence[int] = (64, 64),
    exporter: str = "legacy",
    check_parity: bool = True,
    tolerance: float = 1e-4,
    class_names: Sequence[str] | None = None,
    source: Mapping[str, Any] | None = None,
) -> ExportReport:
    """Export ``model`` to the ONNX file ``out``, checked against torch before it is in place.

    Args:
        model: a :class:`~robustseg.models.SegModel` (exported in eval mode, then restored).
        out: the ``.onnx`` file (an existing one is replaced only by a checked export).
        opset: the ONNX opset.
        dynamic: free batch, height and width; ``False`` fixes them to the probe's.
        value_range, channels, layout: the input convention (:class:`InputConvention`).
        image_size: ``(height, width)`` of the probe (and of a static graph's input).
        exporter: ``"legacy"`` (TorchScript-based) or ``"dynamo"`` (torch.export-based).
        check_parity, tolerance: compare onnxruntime's logits with the model's before
            writing, accepting at most ``tolerance`` of absolute difference.
        class_names, source: the class names and the checkpoint (``{"checkpoint": path,
            "sha256": digest}``) to record.

    Returns:
        The :class:`ExportReport`.

    Raises:
        ConfigError: a bad argument, naming it.
        ExportError: the exporter fails, or the file's logits differ from the model's by more
            than ``tolerance`` (the numbers and the tolerance named; nothing is written).
        MissingDependencyError: onnx or onnxruntime is not installed.
    """
    convention = InputConvention(value_range, channels, layout)
    job = _Job(
        model=model,
        out=Path(out),
        convention=convention,
        opset=check_int("opset", opset, minimum=7),
        exporter=_check_choice("exporter", exporter, EXPORTERS),
        axes=_axes(convention, dynamic),
        probes=_probes(_size(image_size), dynamic),
        tolerance=check_nonnegative_float("tolerance", tolerance) if check_parity else None,
        props=_props(model, convention, class_names, source),
    )
    t0 = time.perf_counter()
    with eval_mode(model), unchecked_inputs(model):
        parity = job.run()
    return ExportReport(
        path=Path(out), sha256=file_sha256(out), opset=job.opset, exporter=job.exporter,
        dynamic_axes=job.axes, convention=convention, parity=parity,
        seconds=time.perf_counter() - t0, source=dict(source or {}),
    )  # fmt: skip


def _props(
    model: nn.Module,
    convention: InputConvention,
    class_names: Sequence[str] | None,
    source: Mapping[str, Any] | None,
) -> dict[str, str]:
    """The metadata properties of the export (:mod:`robustseg.export.metadata`)."""
    return {
        **convention.metadata(),
        **export_props(
            num_classes=int(getattr(model, "num_classes", 0)),
            class_names=class_names,
            source=source or {"checkpoint": None, "sha256": None},
            spec=model_spec(model),
        ),
    }


@dataclass
class _Job:
    """One export: trace into a temporary file, record the metadata, check, put in place."""

    model: nn.Module
    out: Path
    convention: InputConvention
    opset: int
    exporter: str
    axes: dict[str, dict[int, str]]
    probes: list[torch.Tensor]
    tolerance: float | None
    props: dict[str, str]

    def run(self) -> Parity | None:
        """Write the checked file (the model in eval mode, its input checks off)."""
        reference = _reference(self.model, self.probes) if self.tolerance is not None else []
        parity: list[Parity | None] = []
        atomic_write(self.out, lambda tmp: parity.append(self.write(tmp, reference)))
        return parity[0]

    def write(self, tmp: Path, reference: list[np.ndarray]) -> Parity | None:
        """Export into ``tmp`` and check it; raise to leave nothing behind."""
        onnx = require("onnx")
        example = self.convention.to_graph(self.probes[0]).contiguous().to(_device(self.model))
        try:
            _trace(DeployedModel(self.model, self.convention), example, tmp, self.opset,
                   self.exporter, self.axes)  # fmt: skip
        except Exception as exc:  # the exporters raise many types; the message is the news
            first = str(exc).splitlines()[0] if str(exc) else ""
            raise ExportError(
                f"torch's {self.exporter} ONNX exporter failed on {type(self.model).__name__} "
                f"at opset {self.opset}: {type(exc).__name__}: {first}",
                hint="try the other --exporter or another --opset",
            ) from exc
        graph = onnx.load(os.fspath(tmp))
        set_props(graph, self.props)
        _name_axes(graph, self.axes)
        onnx.save(graph, os.fspath(tmp))
        return None if self.tolerance is None else self.check(tmp, reference)

    def check(self, tmp: Path, reference: list[np.ndarray]) -> Parity:
        """The file's parity with the torch logits; refused beyond the tolerance."""
        inputs = [
            self.convention.to_graph(p).contiguous().numpy().astype(np.float32) for p in self.probes
        ]
        try:
            got = run_file(tmp, inputs, label=f"the export for {self.out}")
        except CheckpointError as exc:
            raise ExportError(f"{exc.message}; nothing was written", hint=exc.hint) from None
        parity = compare(got, reference, [i.shape for i in inputs], tolerance=self.tolerance)
        if not parity.passed:
            raise _refuse(parity, self.out)
        return parity


def _device(model: nn.Module) -> torch.device:
    return next((p.device for p in model.parameters()), torch.device("cpu"))
