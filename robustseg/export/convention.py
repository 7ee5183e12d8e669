"""How a deployed graph takes its images: value range, channel order and layout.

A robot's camera pipeline hands over images as it makes them: bytes in 0-255 or floats in
0-1, RGB or BGR, ``[B, C, H, W]`` or ``[B, H, W, C]``. robustseg's models take 0-1 RGB
``[B, 3, H, W]``. An :class:`InputConvention` names the first and converts between the two,
in torch (so the conversion is traced into an exported graph) and in NumPy (to feed a
file's session). The file records it in its metadata (:data:`RANGE_KEY`, ...).

Example:
    >>> import torch
    >>> robot = InputConvention("0-255", "bgr", "nhwc")
    >>> x = torch.rand(1, 3, 4, 5)
    >>> bool(torch.allclose(robot.to_robustseg(robot.from_robustseg(x)), x))
    True
    >>> robot.metadata()["robustseg.layout"]
    'nhwc'
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch

from robustseg.errors import ConfigError

__all__ = [
    "CHANNELS",
    "CHANNELS_KEY",
    "LAYOUTS",
    "LAYOUT_KEY",
    "RANGE_KEY",
    "VALUE_RANGES",
    "InputConvention",
]

#: The value ranges a graph may take: ``0-1`` floats or ``0-255`` (bytes as floats).
VALUE_RANGES = ("0-1", "0-255")
#: The channel orders.
CHANNELS = ("rgb", "bgr")
#: The layouts: channels first or last.
LAYOUTS = ("nchw", "nhwc")
#: The metadata keys of the convention in an exported file.
RANGE_KEY = "robustseg.input_range"
CHANNELS_KEY = "robustseg.channels"
LAYOUT_KEY = "robustseg.layout"
_SCALE = {"0-1": 1.0, "0-255": 255.0}


def _choice(argument: str, value: object, choices: tuple[str, ...]) -> str:
    text = value.strip().lower() if isinstance(value, str) else value
    if text not in choices:
        raise ConfigError(
            f"Expected `{argument}` to be one of {', '.join(choices)}, but got {value!r}",
            hint="say how the camera pipeline hands over its images",
        )
    return str(text)


@dataclass(frozen=True)
class InputConvention:
    """The images a deployed graph takes.

    Args:
        value_range: ``"0-1"`` or ``"0-255"``.
        channels: ``"rgb"`` or ``"bgr"``.
        layout: ``"nchw"`` or ``"nhwc"``.

    Raises:
        ConfigError: a value not among the choices, naming the argument.
    """

    value_range: str = "0-1"
    channels: str = "rgb"
    layout: str = "nchw"

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "value_range", _choice("value_range", self.value_range, VALUE_RANGES)
        )
        object.__setattr__(self, "channels", _choice("channels", self.channels, CHANNELS))
        object.__setattr__(self, "layout", _choice("layout", self.layout, LAYOUTS))

    @classmethod
    def from_metadata(cls, props: Mapping[str, str], *, source: str) -> InputConvention:
        """The convention an exported file records (keys it lacks: robustseg's own).

        Raises:
            ConfigError: a recorded value not among the choices, naming ``source``.
        """
        try:
            return cls(
                props.get(RANGE_KEY, "0-1"),
                props.get(CHANNELS_KEY, "rgb"),
                props.get(LAYOUT_KEY, "nchw"),
            )
        except ConfigError as exc:
            raise ConfigError(f"{source} records a bad input convention: {exc.message}") from None

    @property
    def scale(self) -> float:
        """The value of a full-intensity pixel (1 or 255)."""
        return _SCALE[self.value_range]

    def to_robustseg(self, images: torch.Tensor) -> torch.Tensor:
        """Images in this convention as 0-1 RGB ``[B, 3, H, W]`` (traceable torch ops)."""
        x = images.permute(0, 3, 1, 2) if self.layout == "nhwc" else images
        if self.channels == "bgr":
            x = x[:, [2, 1, 0]]
        return x / self.scale if self.scale != 1.0 else x

    def from_robustseg(self, images: torch.Tensor) -> torch.Tensor:
        """0-1 RGB ``[B, 3, H, W]`` images in this convention (contiguous)."""
        x = images * self.scale if self.scale != 1.0 else images
        if self.channels == "bgr":
            x = x[:, [2, 1, 0]]
        return (x.permute(0, 2, 3, 1) if self.layout == "nhwc" else x).contiguous()

    def size_axes(self) -> tuple[int, int]:
        """The axes of height and width of an input in this convention."""
        return (1, 2) if self.layout == "nhwc" else (2, 3)

    def metadata(self) -> dict[str, str]:
        """The file's metadata properties that record the convention."""
        return {RANGE_KEY: self.value_range, CHANNELS_KEY: self.channels, LAYOUT_KEY: self.layout}
