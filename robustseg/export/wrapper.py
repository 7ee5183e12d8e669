"""The module an export traces: the robot's images in, the model's logits out."""

from __future__ import annotations

import torch
from torch import nn

from robustseg.models.onnx.convention import InputConvention

__all__ = ["DeployedModel"]


class DeployedModel(nn.Module):
    """``model`` behind an input convention: converts the images to 0-1 RGB ``[B, 3, H, W]``
    and calls ``model``'s forward, which normalises and maps classes itself.

    Args:
        model: a :class:`~robustseg.models.SegModel` (any module with its forward contract).
        convention: how the deployed graph takes its images.
    """

    def __init__(self, model: nn.Module, convention: InputConvention) -> None:
        super().__init__()
        self.model = model
        self.convention = convention

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, num_classes, H, W]`` of images in the convention."""
        return self.model(self.convention.from_graph(images))
