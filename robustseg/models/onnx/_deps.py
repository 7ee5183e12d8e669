"""The optional ONNX libraries, imported on demand with one clear error when missing."""

from __future__ import annotations

import importlib
from typing import Any

from robustseg.errors import ConfigError

__all__ = ["require"]

_HINT = 'pip install "robustseg[onnx]" (onnx, onnxruntime and onnx2torch)'


def require(module: str) -> Any:
    """Import ``module`` (``onnx``, ``onnxruntime``, ``onnx2torch``).

    Raises:
        ConfigError: it is not installed; the hint says what to install.
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ConfigError(
            f"The `onnx` model entry needs the package '{module}', which is not installed ({exc})",
            hint=_HINT,
        ) from None
