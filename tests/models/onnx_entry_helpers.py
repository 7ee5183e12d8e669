"""ONNX files for the ``onnx`` entry's tests: tiny networks exported with the legacy exporter."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import torch
from torch import nn

from robustseg.models.onnx.entry import _tiny_network

DYNAMIC = {0: "batch", 2: "height", 3: "width"}


def export(
    net: nn.Module,
    path: Path,
    *,
    example: torch.Tensor | None = None,
    dynamic: bool = True,
    **options: Any,
) -> Path:
    """``net`` as ONNX (opset 16) at ``path``, traced on ``example`` (default one 32x32 NCHW
    image); dynamic batch and size unless ``dynamic=False``."""
    outputs = options.pop("output_names", ["logits"])
    axes = {name: DYNAMIC for name in ["image", *outputs]} if dynamic else None
    example = torch.rand(1, 3, 32, 32) if example is None else example
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            net.eval(), (example,), str(path), dynamo=False,
            opset_version=16, input_names=["image"], output_names=outputs, dynamic_axes=axes,
            **options,
        )  # fmt: skip
    return path


def tiny(num_classes: int = 2) -> nn.Module:
    """The seeded tiny network the entry's ``tiny_files`` exports."""
    return _tiny_network(num_classes)


def tiny_file(folder: Path, num_classes: int = 2, **options: Any) -> Path:
    """The tiny network exported into ``folder``."""
    return export(tiny(num_classes), folder / f"tiny_{num_classes}.onnx", **options)


def sensitive() -> nn.Module:
    """A seeded two-layer conv net whose pixels are near their decision boundary (zero-mean
    filters, no class bias): a few attack steps flip them."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        net = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.ReLU(), nn.Conv2d(8, 2, 1))
    with torch.no_grad():
        net[0].weight.sub_(net[0].weight.mean((1, 2, 3), keepdim=True))
        net[2].bias.zero_()
    return net.eval()


class Deployed(nn.Module):
    """A robot's graph: NHWC, BGR, 0-255 values, its own normalisation, then ``net``."""

    MEAN = (100.0, 110.0, 120.0)  # BGR order, 0-255 units
    STD = (50.0, 60.0, 70.0)

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net
        self.register_buffer("mean", torch.tensor(self.MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(self.STD).view(1, 3, 1, 1))

    def forward(self, x_nhwc: torch.Tensor) -> torch.Tensor:
        """Logits of NHWC BGR images in 0-255 (raw pixel values, normalised here)."""
        x = x_nhwc.permute(0, 3, 1, 2)
        out: torch.Tensor = self.net((x - self.mean) / self.std)
        return out


class TwoOutputs(nn.Module):
    """``net``'s logits and a second output (features), as some exports have."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(logits, first-stage features)``."""
        return self.net(x), self.net.stage1(x)
