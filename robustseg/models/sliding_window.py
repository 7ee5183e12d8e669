"""Sliding-window inference for a model trained at a smaller size than the data.

:class:`SlidingWindow` wraps a :class:`~robustseg.models.SegModel` the way mmsegmentation's
``slide`` test mode does: windows of ``crop`` pixels every ``stride`` pixels cover the image
(the last window of a row or column is moved back to end at the border, so every window but
those of an image smaller than the crop is a full crop); each window's logits are upsampled
to the window, added into the image's logits and divided by the number of windows covering
each pixel. A window larger than the image (an image smaller than the crop) is padded at
its bottom and right with the model's mean colour (0 after normalisation, as
mmsegmentation's pad value) and its logits cropped back.

It is differentiable, so attacks run through it, and honours the SegModel contract (its own
checks and normalisation with the wrapped model's mean/std).

Example:
    >>> import torch
    >>> from robustseg.models.build import build_model
    >>> from robustseg.models.sliding_window import SlidingWindow
    >>> model = build_model("segformer", variant="tiny", num_classes=2, seed=0).eval()
    >>> slide = SlidingWindow(model, crop=32, stride=16)
    >>> slide(torch.rand(1, 3, 48, 80)).shape
    torch.Size([1, 2, 48, 80])
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence

import torch
import torch.nn.functional as F

from robustseg.errors import ConfigError
from robustseg.models.base import LayerTap, SegModel

__all__ = ["SlidingWindow", "parse_window", "window_starts"]


#: Bytes per pixel and channel (input and logits) a window's forward needs at the very
#: least: float32, times a factor for the network's own activations.
_WINDOW_BYTES_PER_VALUE = 4 * 4


def _device_memory(device: torch.device) -> int | None:
    """The memory of ``device`` in bytes (a GPU's, else this machine's), where it is known."""
    if device.type == "cuda":
        return int(torch.cuda.get_device_properties(device).total_memory)
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def _pair(value: int | Sequence[int], name: str) -> tuple[int, int]:
    pair = (value, value) if isinstance(value, int) else tuple(value)
    if len(pair) != 2 or not all(
        isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in pair
    ):
        raise ConfigError(
            f"Expected argument `{name}` to be a positive int or (height, width), but got {value!r}"
        )
    return pair[0], pair[1]


def _side(text: str, option: str, whole: str) -> tuple[int, int]:
    height, times, width = text.strip().lower().partition("x")
    try:
        pair = (int(height), int(width if times else height))
    except ValueError:
        pair = (0, 0)
    if min(pair) < 1:
        raise ConfigError(
            f"Expected `{option}` as CROP or CROP,STRIDE with sizes N or HxW (e.g. 512 or "
            f"512x1024,341), but got {whole!r}",
            hint="CROP is the size the model was trained at; STRIDE defaults to 2/3 of it",
        )
    return pair


def parse_window(
    text: str, option: str = "--sliding-window"
) -> tuple[tuple[int, int], tuple[int, int] | None]:
    """Parse ``"CROP"`` or ``"CROP,STRIDE"``, each ``N`` or ``HxW`` (``"512"``, ``"512,341"``).

    Args:
        text: the option's value.
        option: the option's name, for the error.

    Returns:
        ``(crop, stride)``, stride ``None`` when not given.

    Raises:
        ConfigError: not of that form.
    """
    parts = text.split(",")
    if len(parts) > 2:
        raise ConfigError(
            f"Expected `{option}` as CROP or CROP,STRIDE, but got {text!r}",
            hint="e.g. 512 or 512,341 (HxW for a rectangle: 512x1024,341x682)",
        )
    crop = _side(parts[0], option, text)
    return crop, _side(parts[1], option, text) if len(parts) == 2 else None


def window_starts(size: int, crop: int, stride: int) -> list[int]:
    """Where the windows along one axis start (mmsegmentation's grid).

    Args:
        size: the image's size along the axis.
        crop: the window's size.
        stride: the step between windows.

    Returns:
        The start of each window; the last ends at ``size`` (or the only one starts at 0).
    """
    count = max(size - crop + stride - 1, 0) // stride + 1
    return sorted({max(min(i * stride + crop, size) - crop, 0) for i in range(count)})


class SlidingWindow(SegModel):
    """A SegModel that predicts by sliding ``model`` over the image (see the module docs).

    Args:
        model: the wrapped SegModel (its ``predict`` runs on each window).
        crop: window size, an int or ``(height, width)``: the size the model was trained at.
        stride: step between windows (default: two thirds of the crop, rounded up, as in
            mmsegmentation's usual ``crop 512, stride 341``).

    Raises:
        ConfigError: a model that is not a SegModel, a bad crop or stride, or a stride
            larger than the crop (pixels no window covers).
    """

    def __init__(
        self,
        model: SegModel,
        crop: int | Sequence[int],
        stride: int | Sequence[int] | None = None,
    ) -> None:
        if not isinstance(model, SegModel):
            raise ConfigError(
                f"Expected argument `model` to be a SegModel, but got {type(model).__name__}",
                hint="wrap your own network with robustseg.models.wrap_module first",
            )
        super().__init__(
            model.num_classes,
            mean=model.mean.flatten().tolist(),
            std=model.std.flatten().tolist(),
            check_inputs=model.check_inputs,
        )
        self.model = model
        self.crop = _pair(crop, "crop")
        self.stride = (
            _pair(stride, "stride")
            if stride is not None
            else (-(-2 * self.crop[0] // 3), -(-2 * self.crop[1] // 3))
        )
        if any(s > c for s, c in zip(self.stride, self.crop, strict=True)):
            raise ConfigError(
                f"Expected argument `stride` {self.stride} no larger than `crop` {self.crop}, "
                "or some pixels are in no window"
            )

    def check_fits(self, image_size: Sequence[int], *, option: str = "crop") -> None:
        """Check before any work that windows of ``crop`` can predict images of ``image_size``.

        A window larger than the image is padded to the crop, so its cost grows with the
        crop, not the image: its input and logits alone must fit the memory of the model's
        device. Then one window of zeros is predicted: a crop smaller than the network can
        take (its strided convolutions) fails here, once, not in the middle of a run.

        Args:
            image_size: ``(height, width)`` of the images to predict.
            option: how the crop was given, for the errors (e.g. ``--sliding-window``).

        Raises:
            ConfigError: a crop whose window cannot fit the device's memory, or that the
                network cannot predict.
        """
        crop = f"{self.crop[0]}x{self.crop[1]}"
        reference = next(self.model.parameters(), self.mean)
        window = _WINDOW_BYTES_PER_VALUE * (3 + self.num_classes) * self.crop[0] * self.crop[1]
        memory = _device_memory(reference.device)
        if memory is not None and window > memory:
            raise ConfigError(
                f"Expected `{option}` windows that fit in memory, but one {crop} window needs "
                f"at least {window / 2**30:.1f} GiB, more than the "
                f"{memory / 2**30:.1f} GiB of {reference.device.type}; the images are "
                f"{int(image_size[0])}x{int(image_size[1])}",
                hint="give the crop the model was trained at (no larger than the images)",
            )
        probe = torch.zeros((1, 3, *self.crop), device=reference.device, dtype=reference.dtype)
        try:
            with torch.no_grad():
                self.model.predict(probe)
        except (RuntimeError, ConfigError) as exc:  # a torch error, or the model's own check
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ConfigError(
                f"The model cannot predict a {crop} window of `{option}`: {first}",
                hint="give the crop the model was trained at",
            ) from None

    def _window(self, x: torch.Tensor, top: int, left: int) -> torch.Tensor:
        """The logits of the window at ``(top, left)``, at the window's size in the image."""
        window = x[:, :, top : top + self.crop[0], left : left + self.crop[1]]
        height, width = window.shape[-2:]
        pad = (0, self.crop[1] - width, 0, self.crop[0] - height)
        if any(pad):
            window = F.pad(window, pad, value=0.0)  # 0 is the mean colour once normalised
        logits = self.model.predict(window)
        if logits.shape[-2:] != window.shape[-2:]:
            logits = F.interpolate(
                logits, size=window.shape[-2:], mode="bilinear", align_corners=False
            )
        return logits[:, :, :height, :width]

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, C, H, W]`` of normalised images, averaged over the windows."""
        height, width = x_normalized.shape[-2:]
        tops = window_starts(height, self.crop[0], self.stride[0])
        lefts = window_starts(width, self.crop[1], self.stride[1])
        if len(tops) == 1 and len(lefts) == 1 and (height, width) == self.crop:
            return self._window(x_normalized, 0, 0)
        total = x_normalized.new_zeros(())
        count = x_normalized.new_zeros((1, 1, height, width))
        for top in tops:
            for left in lefts:
                logits = self._window(x_normalized, top, left)
                pad = (left, width - left - logits.shape[-1], top, height - top - logits.shape[-2])
                total = total + F.pad(logits, pad)
                count[:, :, top : top + logits.shape[-2], left : left + logits.shape[-1]] += 1
        return total / count

    def layer_aliases(self) -> dict[str, LayerTap]:
        """The wrapped model's aliases, tapping its modules (under ``model.``)."""
        return {
            name: LayerTap(f"model.{tap.path}", tap.transform)
            for name, tap in self.model.layer_aliases().items()
        }

    def forward_features(
        self, x: torch.Tensor, layers: str | Iterable[str]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Logits and hidden features, for an image that is a single window.

        Features of several windows are not one feature map, so this works only where the
        image fits one window; hidden-feature training runs at the crop size anyway.

        Raises:
            ConfigError: the image is larger than the crop.
        """
        if x.shape[-2] > self.crop[0] or x.shape[-1] > self.crop[1]:
            raise ConfigError(
                f"Expected images no larger than the sliding window {self.crop} for hidden "
                f"features, but got {tuple(x.shape[-2:])}",
                hint="train and tap features on crops of the window's size; the sliding "
                "window is for inference",
            )
        return super().forward_features(x, layers)
