"""The exceptions robustseg raises.

Every error robustseg raises on purpose is a :class:`RobustSegError`, so callers (and the
CLI) can tell a user error, which deserves one clear line, from a bug, which deserves a
traceback. Subclasses also derive from the matching built-in (``ValueError``,
``KeyError``-free ``LookupError``, ``OSError``) so that generic handlers keep working.
"""

from __future__ import annotations


class RobustSegError(Exception):
    """Base class of all errors raised by robustseg on purpose.

    Args:
        message: what went wrong, naming the argument, file or value at fault.
        hint: an optional next step for the user (the CLI prints it under the message).
    """

    def __init__(self, message: str, *, hint: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.hint = hint


class ConfigError(RobustSegError, ValueError):
    """An argument, option or configuration value is invalid."""


class UnknownNameError(ConfigError, LookupError):
    """A registry name is unknown; the message suggests the closest names."""


class DuplicateNameError(RobustSegError):
    """A name is registered twice without asking for an override."""


class PluginError(RobustSegError):
    """A third-party plugin (entry point) could not be loaded."""


class DataError(RobustSegError):
    """A dataset root, image or mask file is missing, corrupt or inconsistent."""


class CheckpointError(RobustSegError):
    """A checkpoint is missing, corrupt, or does not match the model or config."""


class AttackError(RobustSegError):
    """An attack could not run meaningfully (for example, the model outputs NaN)."""


class NumericalError(RobustSegError, ArithmeticError):
    """A model output or a training loss is NaN or infinite, so a score would be meaningless."""


class ExportError(RobustSegError):
    """An exported file (ONNX) could not be made, or does not compute what the model does."""


class MissingDependencyError(RobustSegError, ImportError):
    """An optional dependency is needed for the requested feature but not installed."""


#: Every exception class defined above (``RobustSegError`` and its subclasses).
__all__ = sorted(
    name
    for name, obj in list(globals().items())
    if isinstance(obj, type) and issubclass(obj, RobustSegError)
)
