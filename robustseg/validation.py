"""Argument checks shared by every component and by plugins (torchmetrics-style messages).

Public and stable: plugin authors validate their arguments with the same functions, so
their errors read like the built-ins' ("Expected argument `eps` to be a float in [0, 1],
but got -0.1"). Every check raises :class:`~robustseg.errors.ConfigError` (or
:class:`~robustseg.errors.UnknownNameError` for names) naming the argument and the value.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Sequence
from typing import Any

from robustseg.errors import ConfigError, UnknownNameError

__all__ = [
    "NORMS",
    "check_bool",
    "check_eps",
    "check_int",
    "check_norm",
    "check_positive_float",
    "check_positive_int",
    "close_names",
    "parse_bool",
    "unknown_choice",
]

NORMS = ("linf", "l2")
_NORM_ALIASES = {"linf": "linf", "inf": "linf", "l-inf": "linf", "l_inf": "linf", "l2": "l2"}


def check_norm(norm: Any, *, choices: Sequence[str] = NORMS) -> str:
    """The canonical norm name (``"linf"`` or ``"l2"``) of ``norm``.

    Raises:
        ConfigError: an unknown norm, or one this attack does not support.
    """
    canonical = _NORM_ALIASES.get(norm.lower()) if isinstance(norm, str) else None
    if canonical is None or canonical not in choices:
        raise ConfigError(
            f"Expected argument `norm` to be one of {', '.join(repr(c) for c in choices)}, "
            f"but got {norm!r}"
        )
    return canonical


def check_eps(eps: Any, *, norm: str) -> float:
    """``eps`` as a float: finite, >= 0 and, for L-inf, <= 1 (pixel space).

    An L2 radius may exceed 1 (the L2 norm of a whole image perturbation).

    Raises:
        ConfigError: naming ``eps`` and the value.
    """
    if isinstance(eps, bool) or not isinstance(eps, (int, float)):
        raise ConfigError(f"Expected argument `eps` to be a float, but got {eps!r}")
    value = float(eps)
    if math.isnan(value) or math.isinf(value):
        raise ConfigError(f"Expected argument `eps` to be a finite float, but got {eps}")
    if norm == "linf" and not 0.0 <= value <= 1.0:
        raise ConfigError(
            f"Expected argument `eps` to be a float in [0, 1], but got {eps}",
            hint="eps is in pixel space [0, 1]: 0.01 means 2.55/255",
        )
    if value < 0.0:
        raise ConfigError(f"Expected argument `eps` to be a float >= 0, but got {eps}")
    return value


def check_positive_float(name: str, value: Any) -> float:
    """``value`` as a finite float > 0.

    Raises:
        ConfigError: naming ``name``.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"Expected argument `{name}` to be a float > 0, but got {value!r}")
    out = float(value)
    if not math.isfinite(out) or out <= 0.0:
        raise ConfigError(f"Expected argument `{name}` to be a finite float > 0, but got {value}")
    return out


def check_int(name: str, value: Any, *, minimum: int | None = None) -> int:
    """``value`` as an int (not a bool), optionally ``>= minimum``.

    Raises:
        ConfigError: naming ``name``.
    """
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"Expected argument `{name}` to be an int, but got {value!r}")
    if minimum is not None and value < minimum:
        raise ConfigError(f"Expected argument `{name}` to be an int >= {minimum}, but got {value}")
    return value


def check_bool(name: str, value: Any) -> bool:
    """``value`` as a bool.

    Raises:
        ConfigError: naming ``name``.
    """
    if not isinstance(value, bool):
        raise ConfigError(f"Expected argument `{name}` to be a bool, but got {value!r}")
    return value


def close_names(name: str, choices: Sequence[str], *, n: int = 3, cutoff: float = 0.6) -> list[str]:
    """The ``n`` choices closest to ``name`` (case-insensitive), best first."""
    lowered: dict[str, str] = {}
    for choice in choices:
        lowered.setdefault(choice.lower(), choice)
    matches = difflib.get_close_matches(name.lower(), list(lowered), n=n, cutoff=cutoff)
    return [lowered[m] for m in matches]


def unknown_choice(
    what: str, name: str, choices: Sequence[str], *, n: int = 3, cutoff: float = 0.6
) -> UnknownNameError:
    """An :class:`UnknownNameError` for ``name``, suggesting the closest ``choices``.

    Args:
        what: what ``name`` names, e.g. ``"SegFormer variant"``.
        name: the unknown value.
        choices: the accepted values.
        n: how many suggestions at most.
        cutoff: the similarity a suggestion needs (``difflib`` ratio).

    Returns:
        The error, for the caller to raise.
    """
    close = close_names(name, choices, n=n, cutoff=cutoff)
    shown = ", ".join(choices) if len(choices) <= 12 else ", ".join(choices[:12]) + ", ..."
    if close:
        quoted = " or ".join(f"'{c}'" for c in close)
        return UnknownNameError(f"Unknown {what} '{name}'. Did you mean {quoted}?", hint=shown)
    return UnknownNameError(f"Unknown {what} '{name}'", hint=f"choose one of: {shown}")


def check_positive_int(value: object, name: str, *, low: int = 1, high: int | None = None) -> int:
    """Check that ``value`` is an int in ``[low, high]`` (no upper bound when ``high`` is None).

    Raises:
        ConfigError: naming the argument ``name`` and the accepted range.
    """
    ok = isinstance(value, int) and not isinstance(value, bool)
    if ok and (value < low or (high is not None and value > high)):  # type: ignore[operator]
        ok = False
    if not ok:
        bounds = f"in [{low}, {high}]" if high is not None else f">= {low}"
        raise ConfigError(f"Expected argument `{name}` to be an int {bounds}, but got {value!r}")
    return value  # type: ignore[return-value]


_TRUE = frozenset({"true", "1", "yes", "on"})
_FALSE = frozenset({"false", "0", "no", "off"})


def parse_bool(name: str, value: Any) -> bool:
    """``value`` as a bool, parsed strictly.

    Accepts a bool, the ints 0 and 1, and the strings true/false, 1/0, yes/no, on/off
    (any case). Anything else is an error, never silently True.

    Raises:
        ConfigError: naming ``name`` and the value.
    """
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    if isinstance(value, str):
        lowered = value.strip().lower()
        if lowered in _TRUE:
            return True
        if lowered in _FALSE:
            return False
    raise ConfigError(
        f"Expected argument `{name}` to be a bool (true/false, 1/0, yes/no), but got {value!r}"
    )
