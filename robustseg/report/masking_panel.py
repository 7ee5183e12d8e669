"""The gradient-masking diagnostics and the failed sanity checks, as the report shows them.

``BenchResults.diagnostics`` holds one record per check and (model, defense) (see
:class:`~robustseg.rundir.results.BenchResults`); a failed one, like a sanity warning, gets a
visible warning in every report (terminal: a red line, HTML: a warning box, Markdown: a bold
line), so a robust number that a check puts in doubt is never shown silently.
"""

from __future__ import annotations

import math
from typing import Any

from robustseg.rundir.results import BenchResults

__all__ = [
    "DIAGNOSTIC_COLUMNS",
    "diagnostic_rows",
    "failed_diagnostics",
    "failed_messages",
    "warning_messages",
]

#: The header of the diagnostics table.
DIAGNOSTIC_COLUMNS = ("model", "defense", "check", "eps", "mIoU", "reference mIoU", "result")


def _failed(results: BenchResults) -> list[dict[str, Any]]:
    return [d for d in results.diagnostics if not d.get("passed", False)]


def _sentence(diagnostic: dict[str, Any]) -> str:
    """The warning of a failed check; its message is kept whole, named by the check (and by
    the model, defense and eps unless the message already starts with them)."""
    model, defense = diagnostic.get("model"), diagnostic.get("defense")
    check, message = diagnostic.get("check"), str(diagnostic.get("message", ""))
    if message.startswith(f"{model}/{defense}"):
        return f"{check} check failed: {message}"
    eps = _number(diagnostic.get("eps"), "g")
    return f"{model}/{defense} failed the {check} check at eps {eps}: {message}"


def failed_diagnostics(results: BenchResults) -> list[str]:
    """One warning per failed diagnostic: ``"segformer/at failed the transfer check at eps
    0.01: <its message>"``."""
    return [_sentence(d) for d in _failed(results)]


def failed_messages(results: BenchResults) -> set[str]:
    """The messages of the failed diagnostics (to leave out the sanity warnings that repeat
    them where the diagnostics are shown)."""
    return {str(d.get("message", "")) for d in _failed(results)}


def warning_messages(results: BenchResults) -> list[str]:
    """The messages of every sanity warning, then every failed diagnostic not already among
    them (a failed diagnostic is usually also a sanity warning with the same message)."""
    messages = [f.message for f in results.sanity if f.level == "warning"]
    messages += [_sentence(d) for d in _failed(results) if d.get("message") not in messages]
    return messages


def _number(value: Any, spec: str) -> str:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return "-"
    return "nan" if math.isnan(value) else format(value, spec)


def diagnostic_rows(results: BenchResults) -> list[tuple[list[str], bool, str]]:
    """The diagnostics as table rows.

    Returns:
        ``(cells, passed, message)`` per diagnostic, ``cells`` in the order of
        :data:`DIAGNOSTIC_COLUMNS` (``result`` is ``passed`` or ``FAILED``).
    """
    rows = []
    for d in results.diagnostics:
        passed = bool(d.get("passed", False))
        cells = [
            str(d.get("model", "-")),
            str(d.get("defense", "-")),
            str(d.get("check", "-")),
            _number(d.get("eps"), "g"),
            _number(d.get("value"), ".3f"),
            _number(d.get("reference"), ".3f"),
            "passed" if passed else "FAILED",
        ]
        rows.append((cells, passed, str(d.get("message", ""))))
    return rows
