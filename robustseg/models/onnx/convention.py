"""What an ONNX graph expects as input: :class:`InputConvention`.

robustseg's images are RGB floats in [0, 1], ``[B, 3, H, W]``; a deployed graph may want
0-255 values, BGR channels, NHWC layout and its own normalisation. The convention of a
graph comes from the entry's arguments, else from the file's ``metadata_props``
(``robustseg.input_range``, ``robustseg.channels``, ``robustseg.layout``, ``robustseg.mean``,
``robustseg.std``, as robustseg's exporter writes them), else from the defaults (0-1, RGB,
NCHW, no normalisation); :meth:`InputConvention.describe` says which for every value.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from robustseg.errors import ConfigError

__all__ = ["METADATA_KEYS", "InputConvention", "check_layout", "resolve_convention"]

_CHOICES: dict[str, tuple[str, ...]] = {
    "value_range": ("0-1", "0-255"),
    "channels": ("rgb", "bgr"),
    "layout": ("nchw", "nhwc"),
}
#: The file metadata key of each convention value.
METADATA_KEYS = {
    "value_range": "robustseg.input_range",
    "channels": "robustseg.channels",
    "layout": "robustseg.layout",
    "mean": "robustseg.mean",
    "std": "robustseg.std",
}
_DEFAULTS: dict[str, Any] = {
    "value_range": "0-1",
    "channels": "rgb",
    "layout": "nchw",
    "mean": None,
    "std": None,
}


def _choice(name: str, value: Any, where: str) -> str:
    text = str(value).strip().lower() if isinstance(value, str) else value
    if text not in _CHOICES[name]:
        allowed = " or ".join(repr(c) for c in _CHOICES[name])
        raise ConfigError(f"Expected {where} `{name}` to be {allowed}, but got {value!r}")
    return str(text)


def _triple(name: str, value: Any, where: str) -> tuple[float, float, float] | None:
    if value is None:
        return None
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except ValueError:
            value = None
    try:
        triple = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        triple = ()
    if len(triple) != 3 or any(v != v for v in triple) or (name == "std" and min(triple) <= 0):
        rule = "3 numbers > 0" if name == "std" else "3 numbers"
        raise ConfigError(
            f"Expected {where} `{name}` to be {rule} (one per channel), but got {value!r}"
        )
    return (triple[0], triple[1], triple[2])


@dataclass(frozen=True)
class InputConvention:
    """How robustseg's images become the graph's input.

    Attributes:
        value_range: ``"0-1"`` or ``"0-255"``: the pixel scale the graph takes.
        channels: ``"rgb"`` or ``"bgr"``: the channel order the graph takes.
        layout: ``"nchw"`` or ``"nhwc"``.
        mean: per-channel mean subtracted after scaling (graph units and channel order),
            or ``None``: the graph normalises itself (or takes raw values).
        std: per-channel standard deviation divided by after the mean, or ``None``.
        sources: where each value came from: ``"argument"``, ``"file metadata"`` or
            ``"default"``.
    """

    value_range: str = "0-1"
    channels: str = "rgb"
    layout: str = "nchw"
    mean: tuple[float, float, float] | None = None
    std: tuple[float, float, float] | None = None
    sources: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in _CHOICES:  # stored as checked: "BGR" is "bgr"
            object.__setattr__(
                self, name, _choice(name, getattr(self, name), "the input convention's")
            )
        for name in ("mean", "std"):
            object.__setattr__(
                self, name, _triple(name, getattr(self, name), "the input convention's")
            )

    def to_graph(self, x: torch.Tensor) -> torch.Tensor:
        """The graph input of RGB images ``[B, 3, H, W]`` in [0, 1] (differentiable).

        In order: scale to the value range, flip to BGR, subtract ``mean``, divide by
        ``std``, permute to NHWC (each step only where the convention asks for it).
        """
        if self.value_range == "0-255":
            x = x * 255.0
        if self.channels == "bgr":
            x = x.flip(1)
        if self.mean is not None:
            x = x - torch.tensor(self.mean, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
        if self.std is not None:
            x = x / torch.tensor(self.std, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
        if self.layout == "nhwc":
            x = x.permute(0, 2, 3, 1)
        return x

    def from_graph(self, x: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`to_graph`: graph inputs as RGB ``[B, 3, H, W]`` in [0, 1]
        (traceable torch ops, so an exported wrapper takes the robot's images as they come)."""
        if self.layout == "nhwc":
            x = x.permute(0, 3, 1, 2)
        if self.std is not None:
            x = x * torch.tensor(self.std, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
        if self.mean is not None:
            x = x + torch.tensor(self.mean, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
        if self.channels == "bgr":
            x = x[:, [2, 1, 0]]
        return x / 255.0 if self.value_range == "0-255" else x

    def size_axes(self) -> tuple[int, int]:
        """The axes of height and width of a graph input in this convention."""
        return (1, 2) if self.layout == "nhwc" else (2, 3)

    def metadata(self) -> dict[str, str]:
        """The file metadata properties recording this convention (:data:`METADATA_KEYS`;
        ``mean`` / ``std`` only where set)."""
        props = {METADATA_KEYS[name]: str(getattr(self, name)) for name in _CHOICES}
        for name in ("mean", "std"):
            value = getattr(self, name)
            if value is not None:
                props[METADATA_KEYS[name]] = json.dumps(list(value))
        return props

    @classmethod
    def from_metadata(cls, props: Mapping[str, str], *, source: str) -> InputConvention:
        """The convention a file's metadata properties record (keys absent: the defaults).

        Raises:
            ConfigError: a recorded value that is not allowed, naming ``source`` and the key.
        """
        return _resolve({}, _stored(props), source)

    def describe(self) -> dict[str, Any]:
        """The values and, for each, where it came from."""
        values = {name: getattr(self, name) for name in _DEFAULTS}
        values = {k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}
        return {**values, "sources": dict(self.sources)}


def _stored(props: Mapping[str, str]) -> dict[str, str]:
    """The convention values among a file's metadata properties, by value name."""
    return {name: props[key] for name, key in METADATA_KEYS.items() if key in props}


def resolve_convention(graph: Any, path: str, **given: Any) -> InputConvention:
    """The graph's convention: each value from ``given`` (not ``None``), else the file's
    metadata, else the default.

    Args:
        graph: the ``onnx.ModelProto``.
        path: the file, for the errors.
        **given: ``value_range``, ``channels``, ``layout``, ``mean``, ``std`` as the entry got
            them (``None``: not given).

    Raises:
        ConfigError: a value that is not allowed (naming it, where it came from, and the
            allowed ones).
    """
    props = {p.key: p.value for p in getattr(graph, "metadata_props", ())}
    return _resolve(given, _stored(props), path)


def _resolve(given: Mapping[str, Any], stored: Mapping[str, str], path: str) -> InputConvention:
    values: dict[str, Any] = {}
    sources: dict[str, str] = {}
    for name, default in _DEFAULTS.items():
        if given.get(name) is not None:
            value, source, where = given[name], "argument", "argument"
        elif name in stored:
            value, source = stored[name], "file metadata"
            where = f"'{METADATA_KEYS[name]}' in the metadata of '{path}' for"
        else:
            value, source, where = default, "default", "default"
        if name in _CHOICES:
            values[name] = _choice(name, value, where)
        else:
            values[name] = _triple(name, value, where)
        sources[name] = source
    return InputConvention(**values, sources=sources)


def check_layout(convention: InputConvention, shape: Sequence[int | None], path: str) -> None:
    """Check the declared layout against the graph's input shape (where it is static).

    Raises:
        ConfigError: not a 4-d input, or 3 channels where the other layout has them.
    """
    if len(shape) != 4:
        raise ConfigError(
            f"Expected the image input of the ONNX file '{path}' to have 4 dimensions, but it "
            f"has shape {list(shape)}"
        )
    where = 1 if convention.layout == "nchw" else 3
    other = 3 if where == 1 else 1
    if shape[where] not in (None, 3) or (shape[where] is None and shape[other] == 3):
        found = "nhwc" if convention.layout == "nchw" else "nchw"
        raise ConfigError(
            f"Expected the ONNX file '{path}' to take {convention.layout.upper()} images "
            f"(layout='{convention.layout}', from {convention.sources.get('layout', 'default')}), "
            f"but its input shape is {list(shape)}: 3 channels in {found.upper()} place",
            hint=f"pass layout='{found}'",
        )
