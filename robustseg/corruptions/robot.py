"""Robot-specific corruptions, batched in torch and kornia: names ``robot:*``.

What a robot's camera meets beside the -C benchmarks' corruptions, each at severities 1-5
(the tables below), computed on the images' device. Random parameters (the blur direction,
the flare's position, the sensor noise, the rain drops) are drawn on the CPU from one
generator per image seeded by the image's seed, so the draws are the same on every device
and do not depend on the batch. Sizes are fractions of the image, so a severity means the
same at every resolution.

============================  ==========================================================
``robot:motion-blur``         camera shake: ``kornia.filters.motion_blur``, kernel 2-10 %
                              of the longer side, random direction
``robot:low-light``           under-exposure: gain 0.7-0.15, gamma 1.2-2.0, sensor noise
                              sigma 0.01-0.05
``robot:glare``               a bright radial flare (sun, lamp) in the upper half, screen
                              blended, peak 0.3-1.0
``robot:rain``                ``kornia.augmentation.RandomRain`` streaks, 0.1-0.8 drops per
                              100 pixels, the scene dimmed by 5-25 %
``robot:snow``                ``kornia.augmentation.RandomSnow``: surfaces whitened below a
                              lightness of 0.1-0.5
``robot:jpeg``                ``kornia.enhance.jpeg_codec_differentiable``, quality 25-7
                              (the common ``jpeg_compression``'s qualities)
============================  ==========================================================

kornia is an optional extra (``pip install 'robustseg[corruptions]'``), imported at the
first call.
"""

from __future__ import annotations

import importlib
import math
from types import ModuleType

import torch
from torch import Tensor

from robustseg.corruptions import CORRUPTIONS
from robustseg.corruptions._imagecorruptions import INSTALL_HINT
from robustseg.corruptions.base import Corruption
from robustseg.errors import MissingDependencyError

__all__ = ["Glare", "Jpeg", "LowLight", "MotionBlur", "Rain", "Snow"]


def _kornia(submodule: str) -> ModuleType:
    """``kornia.<submodule>``, or a :class:`MissingDependencyError` with the install hint."""
    try:
        return importlib.import_module(f"kornia.{submodule}")
    except ImportError as exc:
        raise MissingDependencyError(
            f"The robot corruptions need the package kornia ({exc})", hint=INSTALL_HINT
        ) from None


def _uniform(seeds: list[int], count: int) -> Tensor:
    """``[B, count]`` draws of U(0, 1), row ``i`` from a CPU generator seeded by ``seeds[i]``."""
    rows = [torch.rand(count, generator=torch.Generator().manual_seed(s)) for s in seeds]
    return torch.stack(rows)


def _kornia_per_image(augment: torch.nn.Module, images: Tensor, seeds: list[int]) -> Tensor:
    """``augment`` on each image with torch's CPU generator seeded by its seed (restored after)."""
    out = []
    with torch.random.fork_rng(devices=[]):
        for image, seed in zip(images, seeds, strict=True):
            torch.random.default_generator.manual_seed(seed)
            out.append(augment(image[None]))
    return torch.cat(out)


class MotionBlur(Corruption):
    """Camera-shake motion blur (kornia), kernel 2-10 % of the longer side, random direction."""

    name = "robot:motion-blur"
    _fraction = (0.02, 0.035, 0.05, 0.075, 0.1)

    def _corrupt(self, images: Tensor, severity: int, seeds: list[int]) -> Tensor:
        size = max(3, round(self._fraction[severity - 1] * max(images.shape[-2:])) // 2 * 2 + 1)
        angle = (_uniform(seeds, 1)[:, 0] * 180.0).to(images.device, images.dtype)
        direction = torch.zeros_like(angle)
        filters = _kornia("filters")
        return filters.motion_blur(images, size, angle, direction, border_type="reflect")


class LowLight(Corruption):
    """Under-exposure: ``gain * x ** gamma`` plus Gaussian sensor noise."""

    name = "robot:low-light"
    #: (gain, gamma, noise sigma) per severity.
    _levels = (
        (0.7, 1.2, 0.01),
        (0.5, 1.4, 0.02),
        (0.35, 1.6, 0.03),
        (0.25, 1.8, 0.04),
        (0.15, 2.0, 0.05),
    )

    def _corrupt(self, images: Tensor, severity: int, seeds: list[int]) -> Tensor:
        gain, gamma, sigma = self._levels[severity - 1]
        dark = _kornia("enhance").adjust_gamma(images, gamma, gain)
        shape = images.shape[1:]
        noise = torch.stack(
            [torch.randn(shape, generator=torch.Generator().manual_seed(s)) for s in seeds]
        )
        return dark + sigma * noise.to(images.device, images.dtype)


class Glare(Corruption):
    """A bright radial flare (sun, lamp) in the upper half of the image, screen blended."""

    name = "robot:glare"
    _peak = (0.3, 0.45, 0.6, 0.8, 1.0)
    _width = (0.15, 0.2, 0.25, 0.3, 0.35)

    def _corrupt(self, images: Tensor, severity: int, seeds: list[int]) -> Tensor:
        height, width = images.shape[-2:]
        draws = _uniform(seeds, 2).to(images.device, images.dtype)
        cy, cx = draws[:, 0] * 0.5 * height, draws[:, 1] * width
        ys = torch.arange(height, device=images.device, dtype=images.dtype)
        xs = torch.arange(width, device=images.device, dtype=images.dtype)
        dist2 = (ys.view(1, -1, 1) - cy.view(-1, 1, 1)) ** 2 + (
            xs.view(1, 1, -1) - cx.view(-1, 1, 1)
        ) ** 2
        sigma = self._width[severity - 1] * math.hypot(height, width)
        flare = self._peak[severity - 1] * torch.exp(-dist2 / (2 * sigma**2))
        return 1 - (1 - images) * (1 - flare[:, None])


class Rain(Corruption):
    """Rain streaks (kornia's RandomRain) on a dimmed scene."""

    name = "robot:rain"
    #: (drops per pixel, streak length as a fraction of the height, scene brightness).
    _levels = (
        (0.001, 0.03, 0.95),
        (0.002, 0.04, 0.9),
        (0.004, 0.05, 0.85),
        (0.006, 0.06, 0.8),
        (0.008, 0.08, 0.75),
    )

    def _corrupt(self, images: Tensor, severity: int, seeds: list[int]) -> Tensor:
        density, fraction, dim = self._levels[severity - 1]
        height, width = images.shape[-2:]
        drops = max(1, round(density * height * width))
        length = min(height - 1, max(2, round(fraction * height)))
        augment = _kornia("augmentation").RandomRain(
            number_of_drops=(drops, drops),
            drop_height=(length, length),
            drop_width=(-min(2, width - 1), min(2, width - 1)),
            p=1.0,
        )
        return _kornia_per_image(augment, images * dim, seeds)


class Snow(Corruption):
    """Snow cover (kornia's RandomSnow): surfaces below a lightness threshold whitened."""

    name = "robot:snow"
    _coefficient = (0.1, 0.2, 0.3, 0.4, 0.5)
    _brightness = (1.5, 2.0, 2.5, 3.0, 3.5)

    def _corrupt(self, images: Tensor, severity: int, seeds: list[int]) -> Tensor:
        coefficient = self._coefficient[severity - 1]
        brightness = self._brightness[severity - 1]
        augment = _kornia("augmentation").RandomSnow(
            snow_coefficient=(coefficient, coefficient), brightness=(brightness, brightness), p=1.0
        )
        with torch.random.fork_rng(devices=[]):  # its (constant) draws use torch's generator
            return augment(images)


class Jpeg(Corruption):
    """JPEG compression artefacts (kornia's differentiable codec), quality 25 down to 7."""

    name = "robot:jpeg"
    _quality = (25.0, 18.0, 15.0, 10.0, 7.0)

    def _corrupt(self, images: Tensor, severity: int, seeds: list[int]) -> Tensor:
        quality = torch.full(
            (images.shape[0],),
            self._quality[severity - 1],
            device=images.device,
            dtype=images.dtype,
        )
        return _kornia("enhance").jpeg_codec_differentiable(images, quality)


for _cls in (MotionBlur, LowLight, Glare, Rain, Snow, Jpeg):
    CORRUPTIONS.register(_cls.name, obj=_cls)
