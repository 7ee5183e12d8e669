"""Moved to :mod:`robustseg.validation` (re-exported while callers move)."""

from robustseg.validation import check_positive_int, close_names, unknown_choice

__all__ = ["check_positive_int", "close_names", "unknown_choice"]
