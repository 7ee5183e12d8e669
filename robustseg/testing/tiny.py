"""Small inputs of the contract tests: a tiny conv :class:`SegModel` and labelled batches."""

from __future__ import annotations

import torch
from torch import nn

from robustseg.models.base import SegModel

__all__ = ["HEIGHT", "NUM_CLASSES", "WIDTH", "TinySeg", "make_batch", "make_tiny"]

#: Image size of the tests: not divisible by 32 (nor by 16).
HEIGHT, WIDTH = 40, 56
NUM_CLASSES = 3


class TinySeg(SegModel):
    """Two 3x3 convolutions with BatchNorm (so train mode differs from eval mode)."""

    def __init__(self, num_classes: int = NUM_CLASSES, width: int = 8) -> None:
        super().__init__(num_classes)
        self.conv1 = nn.Conv2d(3, width, 3, padding=1)
        self.bn = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, num_classes, 3, padding=1)

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        """Logits at the input resolution."""
        return self.conv2(torch.relu(self.bn(self.conv1(x_normalized))))


def make_tiny(seed: int = 0, num_classes: int = NUM_CLASSES) -> TinySeg:
    """A freshly initialised :class:`TinySeg`, reproducible from ``seed``, in eval mode."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return TinySeg(num_classes).eval()


def make_batch(
    batch: int = 2, seed: int = 0, *, height: int = HEIGHT, width: int = WIDTH
) -> tuple[torch.Tensor, torch.Tensor]:
    """Images in [0, 1] and labels with an ignored 4x4 square in every image."""
    gen = torch.Generator().manual_seed(seed)
    images = torch.rand(batch, 3, height, width, generator=gen)
    labels = torch.randint(0, NUM_CLASSES, (batch, height, width), generator=gen)
    labels[:, :4, :4] = 255
    return images, labels
