"""Running an ONNX file on onnxruntime: :func:`open_session` and :class:`OnnxRuntime`.

One ``InferenceSession`` per file (:func:`open_session`, the one place robustseg opens
them: the entry's runtime, an export's parity check, an INT8 file's report): on the CPU
(``CPUExecutionProvider``, as many intra-op threads as torch uses), or on CUDA where asked
for and onnxruntime has the provider. Its
logits are returned as torch tensors ``[B, C, H, W]`` on the device of the input, whatever
the graph's own layout, upsampled bilinearly to the input size as a SegModel's are.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F

from robustseg.errors import CheckpointError, ConfigError
from robustseg.models.onnx.convention import InputConvention
from robustseg.models.onnx.dependencies import require

__all__ = ["OnnxRuntime", "open_session", "output_layout", "to_nchw"]


def open_session(
    path: str | os.PathLike[str], *, device: str = "cpu", label: str | None = None
) -> Any:
    """An onnxruntime session of the file ``path`` (its own error log silenced: a failure
    is raised, naming ``label``, default the path).

    Args:
        path: the ONNX file (its external data next to it).
        device: ``"cuda"`` prefers onnxruntime's CUDA provider where it has one.
        label: how the error names the file.

    Raises:
        ConfigError: onnxruntime is not installed.
        CheckpointError: onnxruntime cannot load the file, naming it and its message.
    """
    ort = require("onnxruntime")
    options = ort.SessionOptions()
    options.intra_op_num_threads = max(1, torch.get_num_threads())
    options.log_severity_level = 4  # fatal only: errors are raised with the file named
    providers = ["CPUExecutionProvider"]
    if device == "cuda" and "CUDAExecutionProvider" in ort.get_available_providers():
        providers.insert(0, "CUDAExecutionProvider")
    try:
        return ort.InferenceSession(os.fspath(path), sess_options=options, providers=providers)
    except Exception as exc:  # onnxruntime raises its own exception types
        raise CheckpointError(f"onnxruntime cannot load '{label or path}': {exc}") from None


def output_layout(shape: Sequence[int | None]) -> str:
    """Whether the logits output is ``"nchw"`` or ``"nhwc"`` by its declared shape: NHWC
    where only its last dimension is static, else NCHW (what torch exporters write)."""
    if len(shape) == 4 and shape[1] is None and shape[3] is not None:
        return "nhwc"
    return "nchw"


def to_nchw(output: torch.Tensor, layout: str, what: str) -> torch.Tensor:
    """The logits ``[B, C, h, w]`` of a graph output in ``layout``.

    Raises:
        ConfigError: an output that is not a 4-d tensor.
    """
    if output.ndim != 4:
        raise ConfigError(
            f"Expected {what} to output logits of 4 dimensions, but got shape {list(output.shape)}",
            hint="give `output_name` of the logits output",
        )
    return output.permute(0, 3, 1, 2) if layout == "nhwc" else output


class OnnxRuntime:
    """An onnxruntime session on one ONNX file, giving logits as a SegModel's network does.

    Args:
        path: the ONNX file (its external data next to it).
        input_name: the image input.
        output_name: the logits output.
        convention: how images in [0, 1] become the graph's input.
        layout: the logits output's layout (see :func:`output_layout`).
        device: ``"cuda"`` runs on onnxruntime's CUDA provider where it has one.

    Raises:
        ConfigError: onnxruntime is not installed.
        CheckpointError: onnxruntime cannot load the file.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        input_name: str,
        output_name: str,
        convention: InputConvention,
        *,
        layout: str = "nchw",
        device: str = "cpu",
    ) -> None:
        self.path = str(path)
        self.session: Any = open_session(self.path, device=device)
        self.input_name, self.output_name = input_name, output_name
        self.convention, self.layout = convention, layout

    @property
    def providers(self) -> list[str]:
        """The session's execution providers, in order of preference."""
        return list(self.session.get_providers())

    def run(self, graph_input: torch.Tensor) -> torch.Tensor:
        """The raw output for a graph input (already in the graph's convention)."""
        array = graph_input.detach().to("cpu", torch.float32).contiguous().numpy()
        (output,) = self.session.run([self.output_name], {self.input_name: array})
        return torch.from_numpy(output).to(graph_input.device, torch.float32)

    def logits(self, x01: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, C, H, W]`` (float32, on ``x01``'s device) of RGB images in [0, 1]."""
        logits = to_nchw(self.run(self.convention.to_graph(x01)), self.layout, f"'{self.path}'")
        if logits.shape[-2:] != x01.shape[-2:]:
            logits = F.interpolate(
                logits, size=x01.shape[-2:], mode="bilinear", align_corners=False
            )
        return logits
