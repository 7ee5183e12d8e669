"""The one check the contract tests make: :func:`expect`, an assertion that ``python -O``
keeps and whose message names the entry that broke the contract."""

from __future__ import annotations

__all__ = ["expect"]


def expect(condition: object, message: str) -> None:
    """Fail the contract test unless ``condition`` holds.

    Args:
        condition: what the contract requires (its truth value counts).
        message: what was expected, naming the entry (``"'pgd': output above 1"``).

    Raises:
        AssertionError: ``condition`` is false.
    """
    if not condition:
        raise AssertionError(message)
