"""Joint image/mask transforms: resizing and train-time augmentation.

A transform takes ``(image [3, H, W] float in [0, 1], mask [H, W] int64, rng)`` and returns
the transformed pair; geometric transforms move image and mask identically, photometric ones
touch the image only. All randomness comes from the ``numpy.random.Generator`` passed in, which
datasets derive from ``(seed, epoch, index)`` with :func:`item_rng`, so an item's augmentation
is reproducible and differs between epochs.

Images are resized bilinearly with antialiasing, masks by nearest neighbour (pixel centres),
so mask values are never blended.

Example:
    >>> import numpy as np, torch
    >>> image, mask = torch.rand(3, 32, 48), torch.zeros(32, 48, dtype=torch.int64)
    >>> pipeline = default_augmentation(size=(16, 16))
    >>> out_image, out_mask = pipeline(image, mask, item_rng(seed=0, epoch=0, index=3))
    >>> tuple(out_image.shape), tuple(out_mask.shape)
    ((3, 16, 16), (16, 16))
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from robustseg.errors import ConfigError

__all__ = [
    "MAX_SIDE",
    "NATIVE",
    "ColorJitter",
    "Compose",
    "RandomHorizontalFlip",
    "RandomScaledCrop",
    "Resize",
    "SegTransform",
    "build_transform",
    "default_augmentation",
    "item_rng",
    "parse_size",
    "resize_image",
    "resize_mask",
]

_AUGMENT_STREAM = 0x5E6A


#: The size argument that keeps every image at its own size (like ``None``).
NATIVE = "native"
#: The largest side a size argument may ask for (a float32 RGB image of 4096 x 4096 is
#: 192 MiB): a larger one is a typo, which would otherwise fail allocating memory.
MAX_SIDE = 4096


def parse_size(
    size: int | Sequence[int] | str | None, *, name: str = "image_size"
) -> tuple[int, int] | None:
    """Normalise a size argument: ``int`` -> ``(s, s)``, ``(H, W)`` kept, ``None`` kept.

    ``"native"`` (any case) is ``None``: every image keeps its own size. Sides are at most
    :data:`MAX_SIDE`.

    Raises:
        ConfigError: not a positive int, a pair of positive ints up to :data:`MAX_SIDE`,
            ``"native"`` or ``None``.
    """
    if size is None or (isinstance(size, str) and size.strip().lower() == NATIVE):
        return None
    if isinstance(size, int) and not isinstance(size, bool):
        pair: tuple[Any, ...] = (size, size)
    elif isinstance(size, Sequence) and not isinstance(size, str) and len(size) == 2:
        pair = tuple(size)
    else:
        raise ConfigError(
            f"Expected argument `{name}` to be an int, a pair (H, W) of ints or 'native', but "
            f"got {size!r}"
        )
    if not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in pair):
        raise ConfigError(f"Expected argument `{name}` to hold positive ints, but got {size!r}")
    if max(pair) > MAX_SIDE:
        raise ConfigError(
            f"Expected argument `{name}` to hold sides <= {MAX_SIDE}, but got {size!r}",
            hint="keep each image at its own size with 'native'",
        )
    return int(pair[0]), int(pair[1])


def item_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The augmentation generator of one item: a function of ``(seed, epoch, index)`` only."""
    return np.random.default_rng([_AUGMENT_STREAM, int(seed) & 0xFFFFFFFF, int(epoch), int(index)])


def resize_image(image: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear, antialiased resize of ``[3, H, W]`` to ``size = (H', W')``, kept in [0, 1]."""
    if tuple(image.shape[-2:]) == tuple(size):
        return image
    out = F.interpolate(
        image[None], size=size, mode="bilinear", align_corners=False, antialias=True
    )[0]
    return out.clamp_(0.0, 1.0)


def _nearest_index(
    n_in: int, n_out: int, start: float = 0.0, length: float | None = None
) -> torch.Tensor:
    length = float(n_in) if length is None else length
    centres = start + (torch.arange(n_out, dtype=torch.float64) + 0.5) * (length / n_out)
    return centres.floor().long().clamp_(0, n_in - 1)


def resize_mask(mask: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Nearest-neighbour resize of ``[H, W]`` to ``size = (H', W')`` (values never mixed)."""
    if tuple(mask.shape[-2:]) == tuple(size):
        return mask
    rows = _nearest_index(mask.shape[-2], size[0])
    cols = _nearest_index(mask.shape[-1], size[1])
    return mask[rows][:, cols]


class SegTransform(ABC):
    """A joint transform of an ``(image, mask)`` pair driven by a numpy ``Generator``."""

    @abstractmethod
    def __call__(
        self, image: torch.Tensor, mask: torch.Tensor, rng: np.random.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Transform one pair.

        Args:
            image: ``[3, H, W]`` float in [0, 1].
            mask: ``[H, W]`` int64.
            rng: the source of all randomness.

        Returns:
            The transformed ``(image, mask)``.
        """

    def describe(self) -> dict[str, Any]:
        """A JSON-serialisable description (name and parameters), for config hashes."""
        params = {
            k: list(v) if isinstance(v, tuple) else v
            for k, v in vars(self).items()
            if not k.startswith("_")
        }
        return {"name": type(self).__name__, **params}

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self.describe().items() if k != "name")
        return f"{type(self).__name__}({params})"


class Compose(SegTransform):
    """Apply transforms in order.

    Args:
        transforms: the transforms.
    """

    def __init__(self, transforms: Sequence[SegTransform]) -> None:
        self.transforms = list(transforms)

    def __call__(
        self, image: torch.Tensor, mask: torch.Tensor, rng: np.random.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Apply every transform in turn."""
        for transform in self.transforms:
            image, mask = transform(image, mask, rng)
        return image, mask

    def describe(self) -> dict[str, Any]:
        """``{"name": "Compose", "transforms": [...]}``."""
        return {"name": "Compose", "transforms": [t.describe() for t in self.transforms]}

    def __len__(self) -> int:
        return len(self.transforms)


class Resize(SegTransform):
    """Resize to a fixed size: image bilinear with antialiasing, mask nearest neighbour.

    Args:
        size: int or ``(H, W)``.

    Raises:
        ConfigError: a size that is not positive.
    """

    def __init__(self, size: int | Sequence[int]) -> None:
        parsed = parse_size(size, name="size")
        if parsed is None:  # pragma: no cover - parse_size only returns None for None
            raise ConfigError("Expected argument `size`, but got None")
        self.size = parsed

    def __call__(
        self, image: torch.Tensor, mask: torch.Tensor, rng: np.random.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Resize both (no randomness)."""
        return resize_image(image, self.size), resize_mask(mask, self.size)


class RandomHorizontalFlip(SegTransform):
    """Mirror image and mask left-right with probability ``p``.

    Args:
        p: the flip probability in [0, 1].
    """

    def __init__(self, p: float = 0.5) -> None:
        self.p = _check_prob(p, "p")

    def __call__(
        self, image: torch.Tensor, mask: torch.Tensor, rng: np.random.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Flip both, or neither."""
        if rng.random() < self.p:
            return image.flip(-1), mask.flip(-1)
        return image, mask


class RandomScaledCrop(SegTransform):
    """Crop a random window and resize it to the output size (a zoom-in of the scene).

    The window keeps the aspect ratio of the output; its side is ``s`` times the largest
    window of that aspect that fits, ``s`` uniform in ``scale``, placed uniformly. The image
    is resampled bilinearly with antialiasing, the mask by nearest neighbour, from the same
    window.

    Args:
        scale: ``(min, max)`` side fraction, ``0 < min <= max <= 1``.
        size: the output size (int or ``(H, W)``); ``None`` keeps the input size.
        p: probability of cropping at all (otherwise only resized to ``size``).

    Raises:
        ConfigError: an invalid ``scale`` or ``p``.
    """

    def __init__(
        self,
        scale: Sequence[float] = (0.6, 1.0),
        size: int | Sequence[int] | None = None,
        p: float = 1.0,
    ) -> None:
        if (
            not isinstance(scale, Sequence)
            or len(scale) != 2
            or not all(isinstance(s, int | float) for s in scale)
            or not 0.0 < scale[0] <= scale[1] <= 1.0
        ):
            raise ConfigError(
                f"Expected argument `scale` to be (min, max) with 0 < min <= max <= 1, "
                f"but got {scale!r}"
            )
        self.scale = (float(scale[0]), float(scale[1]))
        self.size = parse_size(size, name="size")
        self.p = _check_prob(p, "p")

    def __call__(
        self, image: torch.Tensor, mask: torch.Tensor, rng: np.random.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Crop the same window of both and resize it."""
        h, w = int(image.shape[-2]), int(image.shape[-1])
        out_h, out_w = self.size or (h, w)
        s = rng.uniform(*self.scale)
        crop = rng.random() < self.p
        if not crop:
            return resize_image(image, (out_h, out_w)), resize_mask(mask, (out_h, out_w))
        # The largest window of the output's aspect ratio that fits, scaled by s.
        fit = min(h / out_h, w / out_w)
        ch, cw = max(1.0, out_h * fit * s), max(1.0, out_w * fit * s)
        top = rng.uniform(0.0, h - ch)
        left = rng.uniform(0.0, w - cw)
        # The same integer pixel window for both; the mask samples its pixel centres.
        r0, r1 = math.floor(top), min(h, math.ceil(top + ch))
        c0, c1 = math.floor(left), min(w, math.ceil(left + cw))
        img = resize_image(image[:, r0:r1, c0:c1], (out_h, out_w))
        rows = _nearest_index(h, out_h, start=r0, length=float(r1 - r0))
        cols = _nearest_index(w, out_w, start=c0, length=float(c1 - c0))
        return img, mask[rows][:, cols]


class ColorJitter(SegTransform):
    """Random brightness, contrast and saturation (image only; the mask is untouched).

    Each factor is uniform in ``[1 - x, 1 + x]``: brightness multiplies the image, contrast
    scales around the mean gray level, saturation blends with the grayscale image (ITU-R 601
    luma). The result is clipped to [0, 1].

    Args:
        brightness: ``x`` of the brightness factor, in [0, 1].
        contrast: ``x`` of the contrast factor, in [0, 1].
        saturation: ``x`` of the saturation factor, in [0, 1].
        p: probability of jittering at all.

    Raises:
        ConfigError: a strength outside [0, 1].
    """

    def __init__(
        self,
        brightness: float = 0.3,
        contrast: float = 0.3,
        saturation: float = 0.3,
        p: float = 1.0,
    ) -> None:
        self.brightness = _check_prob(brightness, "brightness")
        self.contrast = _check_prob(contrast, "contrast")
        self.saturation = _check_prob(saturation, "saturation")
        self.p = _check_prob(p, "p")

    def __call__(
        self, image: torch.Tensor, mask: torch.Tensor, rng: np.random.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Jitter the image's colours."""
        factors = rng.uniform(-1.0, 1.0, size=3)
        if rng.random() >= self.p:
            return image, mask
        b = 1.0 + self.brightness * float(factors[0])
        c = 1.0 + self.contrast * float(factors[1])
        s = 1.0 + self.saturation * float(factors[2])
        weights = torch.tensor([0.299, 0.587, 0.114], dtype=image.dtype).view(3, 1, 1)
        out = image * b
        mean = (out * weights).sum(0).mean()
        out = (out - mean) * c + mean
        gray = (out * weights).sum(0, keepdim=True)
        out = gray + (out - gray) * s
        return out.clamp_(0.0, 1.0), mask


def _check_prob(value: float, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 <= value <= 1.0:
        raise ConfigError(f"Expected argument `{name}` to be a float in [0, 1], but got {value!r}")
    return float(value)


def default_augmentation(size: int | Sequence[int] | None = None) -> Compose:
    """The train-time augmentation: scaled crop (to ``size``), horizontal flip, colour jitter.

    Args:
        size: the output size; ``None`` keeps each input's size.

    Returns:
        ``Compose([RandomScaledCrop(size=size), RandomHorizontalFlip(), ColorJitter()])``.
    """
    return Compose([RandomScaledCrop(size=size), RandomHorizontalFlip(), ColorJitter()])


def build_transform(
    image_size: int | Sequence[int] | str | None, augment: bool | SegTransform
) -> Compose:
    """The pipeline a dataset applies to each item.

    Args:
        image_size: the output size, or ``None`` for each item's own size.
        augment: ``False``: resize only; ``True``: :func:`default_augmentation`; a
            :class:`SegTransform`: that transform, then a resize to ``image_size``.

    Returns:
        The pipeline (possibly empty).

    Raises:
        ConfigError: ``augment`` of the wrong type, or an invalid size.
    """
    size = parse_size(image_size)
    if isinstance(augment, SegTransform):
        return Compose([augment, *([Resize(size)] if size else [])])
    if not isinstance(augment, bool):
        raise ConfigError(
            f"Expected argument `augment` to be a bool or a SegTransform, but got {augment!r}"
        )
    if augment:
        return default_augmentation(size)
    return Compose([Resize(size)] if size else [])
