"""The optional ONNX libraries (``pip install "robustseg[onnx]"``), imported on demand.

The ``onnx`` model entry and :mod:`robustseg.export` both import onnx, onnxruntime and
onnx2torch through :func:`require`, never at ``import robustseg``, with one clear error
when one is missing.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from robustseg.errors import MissingDependencyError

__all__ = ["INSTALL_HINT", "require"]

#: How to install what the ONNX features need.
INSTALL_HINT = 'pip install "robustseg[onnx]" (onnx, onnxruntime and onnx2torch)'


def require(module: str, *, needed_by: str = "The ONNX features") -> ModuleType:
    """Import ``module`` (``onnx``, ``onnxruntime``, ``onnxruntime.quantization``, ``onnx2torch``).

    Args:
        module: the module to import.
        needed_by: what needs it, for the message.

    Raises:
        MissingDependencyError: it is not installed; the hint says what to install.
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingDependencyError(
            f"{needed_by} need the package '{module.split('.')[0]}', which is not installed "
            f"({exc})",
            hint=INSTALL_HINT,
        ) from None
