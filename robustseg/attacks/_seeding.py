"""Moved to :mod:`robustseg.seeding` (re-exported while callers move)."""

from robustseg.seeding import RandomSource, derive_seed

__all__ = ["RandomSource", "derive_seed"]
