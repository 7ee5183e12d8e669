"""onnx and onnxruntime, imported when an export needs them (never at ``import robustseg``)."""

from __future__ import annotations

import importlib
from types import ModuleType

from robustseg.errors import MissingDependencyError

#: How to install what exporting needs.
INSTALL_HINT = 'pip install "robustseg[onnx]"'


def require(name: str) -> ModuleType:
    """The module ``name`` (``onnx``, ``onnxruntime``, ``onnxruntime.quantization``...).

    Raises:
        MissingDependencyError: it is not installed, with the install command as hint.
    """
    try:
        return importlib.import_module(name)
    except ImportError:
        raise MissingDependencyError(
            f"Exporting to ONNX needs the package '{name.split('.')[0]}', which is not installed",
            hint=INSTALL_HINT,
        ) from None
