"""Expectation over transformation (EOT) for floor patches: sampling and placement.

A :class:`Transforms` batch holds one draw per image: where the patch lies (its centre
pixel), its scale, its rotation on the floor, and the photometric changes the camera
applies (brightness, contrast, blur, noise). :func:`sample` draws it from a
:class:`~robustseg.seeding.RandomSource` (per image with sample ids, and a new draw at
every call, so per step); :func:`place` pastes the patch with kornia's differentiable
homography warp (the gradient reaches the patch pixels).

The perspective is that of a forward-looking pinhole camera at height 1 over a flat
floor, focal length ``H`` pixels, horizon at row ``horizon * H``: a floor square whose
centre is seen at pixel ``(cx, cy)`` lies at depth ``Z = f / (cy - y_h)``; its corners are
projected exactly, so it is a trapezoid, narrower at its far (upper) edge, and smaller
further up the image. Its side on the floor is chosen so that, centred on the bottom row
of the image (the nearest floor), it would cover about ``(side * scale)**2`` pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from robustseg.seeding import RandomSource

__all__ = [
    "EOTRanges",
    "Transforms",
    "corners",
    "describe_ranges",
    "loss_region",
    "place",
    "sample",
]

#: The smallest distance of a patch centre below the horizon, as a fraction of the height.
_MIN_DEPTH = 0.25
#: Floor-square corners (lateral, forward): top-left (far), top-right, bottom-right, bottom-left.
_CORNERS = ((-0.5, 0.5), (0.5, 0.5), (0.5, -0.5), (-0.5, -0.5))


@dataclass(frozen=True)
class EOTRanges:
    """The ranges transformations are drawn from (uniformly).

    Attributes:
        scale: ``(low, high)`` factor on the patch side.
        rotation: the largest rotation on the floor, in degrees (drawn in ``[-r, r]``).
        perspective: project the floor square through the camera (else a rotated square).
        horizon: the horizon row as a fraction of the image height.
        brightness: the largest additive brightness change.
        contrast: the largest relative contrast change (factor in ``[1 - c, 1 + c]``).
        blur: the largest Gaussian blur sigma in pixels (drawn in ``[0, blur]``).
        noise: the largest standard deviation of the Gaussian pixel noise.
    """

    scale: tuple[float, float] = (0.9, 1.1)
    rotation: float = 20.0
    perspective: bool = True
    horizon: float = 0.4
    brightness: float = 0.1
    contrast: float = 0.1
    blur: float = 1.0
    noise: float = 0.02


@dataclass
class Transforms:
    """One transformation per image (tensors of batch size ``B``).

    Attributes:
        centre: ``[B, 2]`` the patch centre ``(x, y)`` in pixels.
        valid: ``[B]`` bool, ``False`` where the image has no placement region (skipped).
        scale, angle, brightness, contrast, sigma, noise_std: ``[B]`` each (``angle`` in
            radians).
    """

    centre: Tensor
    valid: Tensor
    scale: Tensor
    angle: Tensor
    brightness: Tensor
    contrast: Tensor
    sigma: Tensor
    noise_std: Tensor


def _pick_centres(region: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    """A pixel of each image's ``region`` ``[B, H, W]`` chosen by ``u`` in [0, 1) ``[B]``.

    Returns:
        ``([B, 2] (x, y) centres, [B] whether the region has a pixel)``; an empty region
        gets the image centre.
    """
    batch, height, width = region.shape
    flat = region.reshape(batch, -1)
    counts = flat.sum(dim=1)
    rank = (u * counts).floor().long().clamp(min=0)
    rank = torch.minimum(rank, (counts - 1).clamp(min=0))
    order = torch.cumsum(flat.long(), dim=1) - 1
    index = torch.where(flat & (order == rank[:, None]), 1, 0).argmax(dim=1)
    index = torch.where(counts > 0, index, (height // 2) * width + width // 2)
    centre = torch.stack([index % width, index // width], dim=1).to(u.dtype)
    return centre, counts > 0


def sample(region: Tensor, ranges: EOTRanges, rng: RandomSource, dtype: torch.dtype) -> Transforms:
    """Draw one transformation per image, the centre uniformly among ``region``'s pixels.

    Args:
        region: ``[B, H, W]`` bool, where a patch centre may lie.
        ranges: the ranges to draw from.
        rng: the random source (one generator per image with sample ids).
        dtype: the floating dtype of the draws.

    Returns:
        The transformations.
    """
    u = rng.uniform_(torch.empty(region.shape[0], 7, dtype=dtype, device=region.device), 0, 1)
    centre, valid = _pick_centres(region, u[:, 0])
    low, high = ranges.scale
    return Transforms(
        centre=centre,
        valid=valid,
        scale=low + (high - low) * u[:, 1],
        angle=math.radians(ranges.rotation) * (2 * u[:, 2] - 1),
        brightness=ranges.brightness * (2 * u[:, 3] - 1),
        contrast=1 + ranges.contrast * (2 * u[:, 4] - 1),
        sigma=ranges.blur * u[:, 5],
        noise_std=ranges.noise * u[:, 6],
    )


def corners(t: Transforms, side: int, size: tuple[int, int], ranges: EOTRanges) -> Tensor:
    """The image positions ``[B, 4, 2]`` (x, y) of the patch's corners (TL, TR, BR, BL)."""
    height, width = size
    offsets = torch.tensor(_CORNERS, dtype=t.scale.dtype, device=t.scale.device)
    cos, sin = torch.cos(t.angle)[:, None], torch.sin(t.angle)[:, None]
    lateral = cos * offsets[:, 0] - sin * offsets[:, 1]  # [B, 4]
    forward = sin * offsets[:, 0] + cos * offsets[:, 1]
    cx, cy = t.centre[:, 0:1], t.centre[:, 1:2]
    if not ranges.perspective:
        w = side * t.scale[:, None]
        return torch.stack([cx + w * lateral, cy - w * forward], dim=-1)
    focal, y_h = float(height), ranges.horizon * height
    below = (cy - y_h).clamp(min=_MIN_DEPTH * height)
    depth = focal / below
    x0 = (cx - width / 2) * depth / focal
    nearest = max(height - y_h, _MIN_DEPTH * height)  # the bottom row, below the horizon
    floor_side = side * t.scale[:, None] * math.sqrt(focal / nearest**3)
    z = torch.maximum(depth + floor_side * forward, 0.25 * depth)  # a huge patch: not behind
    x = width / 2 + focal * (x0 + floor_side * lateral) / z
    y = y_h + focal / z
    y = y + (cy - y_h - below)  # a centre closer to the horizon keeps its own row
    return torch.stack([x, y], dim=-1)


def _blur(tensor: Tensor, sigma: Tensor, max_sigma: float) -> Tensor:
    import kornia

    size = 2 * math.ceil(2 * max_sigma) + 1
    sig = sigma.clamp(min=1e-3)[:, None].expand(-1, 2)
    return kornia.filters.gaussian_blur2d(tensor, (size, size), sig, border_type="constant")


def _horizons(t: Transforms, height: int, ranges: EOTRanges) -> Tensor:
    """Each image's horizon row ``[B]`` in its patch's homography (far above: none)."""
    if not ranges.perspective:
        return torch.full_like(t.scale, -float(height) * 4)
    cy = t.centre[:, 1]
    return cy - (cy - ranges.horizon * height).clamp(min=_MIN_DEPTH * height)


def _warp_window(
    src: Tensor,
    square: Tensor,
    quad: Tensor,
    size: tuple[int, int],
    top: Tensor,
    t: Transforms,
    ranges: EOTRanges,
) -> Tensor:
    """``src`` ``[B, C, s, s]`` warped onto ``quad`` ``[B, 4, 2]``, blurred, pasted into ``size``.

    Each image's patch is warped and blurred (sigma ``t.sigma``) in a window around its
    own quad only, large enough on every side for the blur and below row ``top`` ``[B]``
    (the horizon, where a floor homography sends pixels to infinity): cheap, and
    independent of batch-mates.
    """
    import kornia
    from torch.nn import functional as F

    height, width = size
    margin = math.ceil(2 * ranges.blur) + 2
    homography = kornia.geometry.transform.get_perspective_transform(
        square.expand(src.shape[0], -1, -1), quad
    )
    limit = torch.tensor([width - 1, height - 1], device=quad.device) + margin
    low = (quad.detach().amin(dim=1).floor().long() - margin).clamp(min=-margin)  # [B, 2]
    high = torch.minimum(quad.detach().amax(dim=1).ceil().long() + margin, limit)
    low[:, 1] = torch.maximum(low[:, 1], top.detach().floor().long() + 1)
    high = torch.maximum(high, low)
    pasted = []
    for i in range(src.shape[0]):
        x0, y0 = (int(v) for v in low[i])
        box_w, box_h = int(high[i, 0]) - x0 + 1, int(high[i, 1]) - y0 + 1
        shift = torch.eye(3, dtype=src.dtype, device=src.device)
        shift[0, 2], shift[1, 2] = -x0, -y0
        window = kornia.geometry.transform.warp_perspective(
            src[i : i + 1], shift @ homography[i : i + 1], (box_h, box_w), align_corners=True
        )
        if ranges.blur > 0:
            window = _blur(window, t.sigma[i : i + 1], ranges.blur)
        pad = (x0, width - x0 - box_w, y0, height - y0 - box_h)
        pasted.append(F.pad(window[0], pad))
    return torch.stack(pasted)


def place(
    images: Tensor,
    patch: Tensor,
    t: Transforms,
    quad: Tensor,
    ranges: EOTRanges,
    *,
    clip: Tensor | None = None,
    noise: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Paste ``patch`` into ``images`` under the transformations ``t`` (differentiable).

    The patch gets its brightness and contrast change, is warped by the homography from
    its square to ``quad`` (kornia ``get_perspective_transform`` / ``warp_perspective``,
    bilinear), blurred with its coverage (so its edges blend like a camera's), clipped
    to ``clip`` (the floor hides nothing; whatever is not floor hides the patch) and
    noised. Images whose ``t.valid`` is false are returned unchanged.

    Args:
        images: ``[B, 3, H, W]`` in [0, 1].
        patch: ``[3, s, s]`` in [0, 1] (any resolution: the warp scales it).
        t: one transformation per image.
        quad: ``[B, 4, 2]`` where the patch's corners go (:func:`corners`).
        ranges: the ranges ``t`` was drawn from (the blur bound).
        clip: ``[B, H, W]`` bool, where the patch may show (``None``: everywhere).
        noise: ``[B, 3, H, W]`` standard normal noise (``None``: no noise).

    Returns:
        ``(scenes [B, 3, H, W] in [0, 1], coverage [B, 1, H, W] in [0, 1])``.
    """
    import kornia

    batch, _, height, width = images.shape
    side = patch.shape[-1]
    src = patch.to(images.dtype).unsqueeze(0).expand(batch, -1, -1, -1)
    src = kornia.enhance.adjust_contrast(src, t.contrast, clip_output=False)
    src = kornia.enhance.adjust_brightness(src, t.brightness, clip_output=True)
    square = torch.tensor(
        [[0, 0], [side - 1, 0], [side - 1, side - 1], [0, side - 1]],
        dtype=images.dtype,
        device=images.device,
    )
    ones = torch.ones(batch, 1, side, side, dtype=images.dtype, device=images.device)
    top = _horizons(t, height, ranges)
    both = _warp_window(
        torch.cat([src, ones], dim=1), square, quad, (height, width), top, t, ranges
    )
    keep = t.valid.to(images.dtype)[:, None, None, None]
    if clip is not None:
        keep = keep * clip.to(images.dtype)[:, None]
    warped, coverage = both[:, :3] * keep, both[:, 3:] * keep
    if noise is not None:
        warped = warped + coverage * noise * t.noise_std[:, None, None, None]
    scenes = (images * (1 - coverage) + warped).clamp(0.0, 1.0)
    return scenes, coverage


def loss_region(quad: Tensor, size: tuple[int, int], reach: float | None) -> Tensor | None:
    """Pixels near the patch: its bounding box grown by ``reach`` times its size per side.

    Args:
        quad: ``[B, 4, 2]`` the patch corners (:func:`corners`).
        size: ``(H, W)``.
        reach: the growth factor; ``None`` for the whole image (returns ``None``).

    Returns:
        ``[B, H, W]`` bool, or ``None``.
    """
    if reach is None:
        return None
    low, high = quad.min(dim=1).values, quad.max(dim=1).values  # [B, 2]
    grow = (high - low) * reach
    low, high = low - grow, high + grow
    ys = torch.arange(size[0], device=quad.device, dtype=quad.dtype)[None, :, None]
    xs = torch.arange(size[1], device=quad.device, dtype=quad.dtype)[None, None, :]
    inside_x = (xs >= low[:, 0, None, None]) & (xs <= high[:, 0, None, None])
    inside_y = (ys >= low[:, 1, None, None]) & (ys <= high[:, 1, None, None])
    return inside_x & inside_y


def describe_ranges(ranges: EOTRanges) -> dict[str, Any]:
    """``ranges`` as a JSON-serialisable dict (for attack descriptions)."""
    return {
        "scale": list(ranges.scale),
        "rotation": ranges.rotation,
        "perspective": ranges.perspective,
        "horizon": ranges.horizon,
        "brightness": ranges.brightness,
        "contrast": ranges.contrast,
        "blur": ranges.blur,
        "noise": ranges.noise,
    }
