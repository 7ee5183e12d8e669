"""A graph run as a SegModel's network: :class:`GraphModel` (convention -> graph -> logits).

The same pipeline runs the converted torch module (gradients, training) and onnxruntime
(:class:`RuntimeNet`, scoring only), so both see the same images: the input convention, a
fixed-size graph's resize or sliding window (:func:`fixed_size_model`), the output layout
and the class map.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from robustseg.errors import ConfigError
from robustseg.models.base import SegModel
from robustseg.models.class_map import ClassMap
from robustseg.models.onnx.convention import InputConvention
from robustseg.models.onnx.runtime import OnnxRuntime, to_nchw
from robustseg.models.onnx.shape_folding import ShapeFolding
from robustseg.models.sliding_window import SlidingWindow

__all__ = [
    "FIXED_SIZE_POLICIES",
    "GraphModel",
    "ResizedModel",
    "RuntimeNet",
    "UnnormalizedModel",
    "fixed_size_model",
]

#: How a graph with a static input size takes images of another size.
FIXED_SIZE_POLICIES = ("resize", "window")


class RuntimeNet(nn.Module):
    """onnxruntime as a module (no gradients): graph input -> raw graph output."""

    def __init__(self, runtime: OnnxRuntime) -> None:
        super().__init__()
        self.runtime = runtime

    def forward(self, graph_input: torch.Tensor) -> torch.Tensor:
        """The runtime's output for ``graph_input``."""
        return self.runtime.run(graph_input)


class UnnormalizedModel(SegModel):
    """A SegModel whose ``predict`` takes images in [0, 1] as they are: mean 0, std 1, and no
    normalisation step at all (a graph's own normalisation is part of its input convention;
    an export of such a model writes no no-op ``Sub`` / ``Div``)."""

    def __init__(self, num_classes: int, *, check_inputs: bool = False) -> None:
        super().__init__(
            num_classes, mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0), check_inputs=check_inputs
        )

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` itself."""
        return x


class GraphModel(UnnormalizedModel):
    """``net`` (a converted module or :class:`RuntimeNet`) under the SegModel contract.

    Its mean is 0 and std 1 (its ``predict`` gets images in [0, 1]): the graph's own
    normalisation is in ``convention.to_graph``.

    Args:
        net: the graph as a module: graph input -> raw output.
        num_classes: the dataset's classes.
        convention: the graph's input convention.
        layout: the output's layout (``"nchw"`` / ``"nhwc"``).
        classes: a class map from the graph's classes, or ``None``.
        batch: the graph's static batch size, or ``None`` (dynamic).
        what: how errors name the graph.
        output_index: the position of the logits among the graph's outputs (a converted
            graph with several outputs returns them all).
    """

    def __init__(
        self,
        net: nn.Module,
        num_classes: int,
        *,
        convention: InputConvention,
        layout: str,
        classes: ClassMap | None,
        batch: int | None,
        what: str,
        output_index: int = 0,
    ) -> None:
        super().__init__(num_classes)
        self.net = net
        self.convention, self.layout, self.batch, self.what = convention, layout, batch, what
        self.classes, self.output_index = classes, output_index
        # A converted graph runs its shape computation once per input shape.
        self.folding = ShapeFolding.of(net)

    def raw(self, x01: torch.Tensor) -> torch.Tensor:
        """The graph's own logits ``[B, M, h, w]`` of images in [0, 1]."""
        if self.batch is not None and x01.shape[0] != self.batch:
            if x01.shape[0] % self.batch:
                raise ConfigError(
                    f"{self.what} takes batches of {self.batch} images (a static batch size), "
                    f"but got {x01.shape[0]}",
                    hint=f"use a batch size that is a multiple of {self.batch}",
                )
            return torch.cat([self.raw(part) for part in x01.split(self.batch)])
        run = self.net if self.folding is None else self.folding
        output = run(self.convention.to_graph(x01))
        if isinstance(output, (list, tuple)):
            output = output[self.output_index]
        return to_nchw(output, self.layout, self.what)

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        """Dataset-class logits (the class map applied, the channel count checked)."""
        logits = self.raw(x_normalized)
        if self.classes is not None:
            return self.classes(logits)
        if logits.shape[1] != self.num_classes:
            raise ConfigError(
                f"Expected {self.what} to output `num_classes`={self.num_classes} channels, "
                f"but got {logits.shape[1]} (shape {list(logits.shape)})",
                hint=f"pass num_classes={logits.shape[1]}, or class_map= with model_classes=",
            )
        return logits


class ResizedModel(UnnormalizedModel):
    """A fixed-size ``model`` taking any size: images resized to ``size`` (bilinear,
    differentiable), logits resized back by the SegModel contract."""

    def __init__(self, model: GraphModel, size: Sequence[int]) -> None:
        super().__init__(model.num_classes)
        self.model = model
        self.size = (int(size[0]), int(size[1]))

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        """Logits at the graph's size of images resized to it."""
        if tuple(x_normalized.shape[-2:]) != self.size:
            x_normalized = F.interpolate(
                x_normalized, size=self.size, mode="bilinear", align_corners=False
            )
        return self.model.predict(x_normalized)


def fixed_size_model(model: GraphModel, size: tuple[int, int] | None, policy: str) -> Any:
    """``model`` itself (dynamic size), or under the fixed-size ``policy``; the path of its
    ``net`` inside the returned model."""
    if size is None:
        return model, "net"
    if policy == "window":
        return SlidingWindow(model, crop=size), "model.net"
    return ResizedModel(model, size), "model.net"
