"""The bench's ``export`` key: write each training's best checkpoint as an ONNX file.

In a TOML config::

    export = true                                   # ONNX files with the defaults
    export = { opset = 17, int8 = "dynamic" }       # and an INT8 copy of each

After each training its best checkpoint is exported to ``OUT/exports/<model>__<defense>.onnx``
(:meth:`robustseg.rundir.layout.RunDir.export_file`), checked against torch on onnxruntime
(:mod:`robustseg.export`), and the file's path, digest and parity go into the training's
record (``export`` in results.json's ``trainings``). A rerun keeps an export whose recorded
checkpoint digest and settings match. Every key is optional: ``opset`` 17, ``int8``
``false`` (``"dynamic"``, or ``"static"`` calibrated on the first 32 training images),
``input_range`` ``"0-1"``, ``channels`` ``"rgb"``, ``layout`` ``"nchw"``, ``exporter``
``"legacy"``, ``dynamic`` ``true``, ``tolerance`` 1e-4; the probe size is the bench's
``image_size`` (64 with ``"native"``). Exporting changes no score, so the key is no part
of the config hash or of any cache key.

Example:
    >>> parse_export("export", {"int8": "dynamic"})["int8"]
    'dynamic'
    >>> parse_export("export", False) is None
    True
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from robustseg.errors import ConfigError
from robustseg.validation import check_int, check_nonnegative_float, close_names, parse_bool

__all__ = ["DEFAULT_EXPORT", "parse_export"]

#: The values of the keys an ``export`` table leaves out.
DEFAULT_EXPORT: dict[str, Any] = {
    "opset": 17,
    "int8": None,
    "input_range": "0-1",
    "channels": "rgb",
    "layout": "nchw",
    "exporter": "legacy",
    "dynamic": True,
    "tolerance": 1e-4,
}
_CHOICES = {
    "int8": (None, "dynamic", "static"),
    "input_range": ("0-1", "0-255"),
    "channels": ("rgb", "bgr"),
    "layout": ("nchw", "nhwc"),
    "exporter": ("legacy", "dynamo"),
}


def _value(where: str, key: str, value: Any) -> Any:
    if key == "opset":
        return check_int(where, value, minimum=7)
    if key == "dynamic":
        return parse_bool(where, value)
    if key == "tolerance":
        return check_nonnegative_float(where, value)
    if key == "int8" and value is False:
        return None
    if value not in _CHOICES[key]:
        shown = ", ".join(repr(c) if isinstance(c, str) else "false" for c in _CHOICES[key])
        raise ConfigError(f"Expected `{where}` to be one of {shown}, but got {value!r}")
    return value


def parse_export(name: str, value: Any) -> dict[str, Any] | None:
    """``export``: ``true`` (the defaults), ``false`` (none), or a table of the keys of
    :data:`DEFAULT_EXPORT`, checked (left-out keys get their defaults).

    Raises:
        ConfigError: another type, an unknown key (with the closest), or a bad value,
            naming ``export.<key>``.
    """
    if isinstance(value, bool):
        return dict(DEFAULT_EXPORT) if value else None
    if not isinstance(value, Mapping):
        raise ConfigError(
            f"Expected `{name}` to be true, false or a table, but got {value!r}",
            hint='e.g. export = { opset = 17, int8 = "dynamic" }',
        )
    out = dict(DEFAULT_EXPORT)
    for key, item in value.items():
        if key not in DEFAULT_EXPORT:
            close = close_names(str(key), list(DEFAULT_EXPORT), n=1)
            more = f" Did you mean `{name}.{close[0]}`?" if close else ""
            raise ConfigError(
                f"Unknown key `{name}.{key}`.{more}", hint=f"keys: {', '.join(DEFAULT_EXPORT)}"
            )
        out[key] = _value(f"{name}.{key}", key, item)
    return out
