"""Models with known certificates for the certify tests."""

from __future__ import annotations

import torch

from robustseg.models.base import IMAGENET_MEAN, SegModel

#: An image at the normalisation's mean: its normalised value is the noise alone.
MEAN_IMAGE = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1).expand(1, 3, 32, 32).contiguous()


class Constant(SegModel):
    """Ignores its input: class 1 in the left half, class 0 in the right half."""

    def __init__(self) -> None:
        super().__init__(num_classes=2)

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        width = x_normalized.shape[-1]
        left = (torch.arange(width, device=x_normalized.device) < width // 2).float()
        logits = torch.stack([1 - left, left]).view(1, 2, 1, width)
        shape = (x_normalized.shape[0], 2, *x_normalized.shape[-2:])
        return logits.expand(shape) + 0 * x_normalized[:, :2]


class NoiseFollower(SegModel):
    """Class 1 where the (normalised) red channel is positive: on :data:`MEAN_IMAGE` the
    prediction is the sign of the noise, a coin flip per pixel and sample."""

    def __init__(self) -> None:
        super().__init__(num_classes=2)

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        red = x_normalized[:, :1]
        return torch.cat([-red, red], dim=1)


class Halfspaces(SegModel):
    """Pixel ``p`` is class 1 where ``w . x + b_p > 0`` (``w`` one unit vector for all pixels,
    pixel space, no normalisation): its smoothed class has probability ``Phi(margin /
    sigma)``, so a certificate at radius ``R`` is exact (margin > R) and PGD-L2 along ``-w``
    is the optimal attack. The offsets give ``image`` margins evenly spread over
    ``[-spread, spread]``."""

    def __init__(self, image: torch.Tensor, spread: float, seed: int = 0) -> None:
        super().__init__(num_classes=2, mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0))
        w = torch.randn(image.shape, generator=torch.Generator().manual_seed(seed))
        self.register_buffer("w", w / w.norm())
        pixels = image.shape[-2] * image.shape[-1]
        margins = torch.linspace(-spread, spread, pixels)[torch.randperm(pixels)]
        self.register_buffer("b", margins.view(image.shape[-2:]) - (self.w * image).sum())

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        score = (x_normalized * self.w).flatten(1).sum(dim=1).view(-1, 1, 1) + self.b
        return torch.stack([-score, score], dim=1)
