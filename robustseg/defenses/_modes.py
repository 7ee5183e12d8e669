"""Moved to :mod:`robustseg._modes` (re-exported while callers move)."""

from robustseg._modes import module_mode

__all__ = ["module_mode"]
