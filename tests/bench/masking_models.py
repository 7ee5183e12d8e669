"""Factory models for the gradient-masking diagnostics tests (``factory`` model entries).

``quantised`` rounds its input before a small conv net: ``torch.round`` has a zero
gradient everywhere, so every gradient-based attack sees a zero gradient and stays at its
start, while the model is as easy to fool as any other by a gradient-free search.
"""

from __future__ import annotations

import torch
from torch import nn

from robustseg.models._tinynet import TinyConvNet


class QuantisedInput(nn.Module):
    """``TinyConvNet`` on the input rounded to ``1 / levels`` steps (no straight-through)."""

    def __init__(self, num_classes: int, levels: float = 2.0) -> None:
        super().__init__()
        self.levels = levels
        self.net = TinyConvNet(num_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(torch.round(x * self.levels) / self.levels)


def quantised(num_classes: int, levels: float = 2.0) -> nn.Module:
    """The gradient-masking model."""
    return QuantisedInput(num_classes, levels)


def plain(num_classes: int) -> nn.Module:
    """The same network without the rounding: a normal model."""
    return TinyConvNet(num_classes)
