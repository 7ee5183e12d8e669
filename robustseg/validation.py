"""Argument checks shared by every component and by plugins (torchmetrics-style messages).

Public and stable: plugin authors validate their arguments with the same functions, so
their errors read like the built-ins' ("Expected argument `eps` to be a float in [0, 1],
but got -0.1"). Every check raises :class:`~robustseg.errors.ConfigError` (or
:class:`~robustseg.errors.UnknownNameError` for names) naming the argument and the value.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

from robustseg.errors import ConfigError, UnknownNameError

__all__ = [
    "NORMS",
    "SEED_RANGE",
    "check_bool",
    "check_eps",
    "check_int",
    "check_nonnegative_float",
    "check_norm",
    "check_positive_float",
    "check_positive_int",
    "check_seed",
    "close_names",
    "parse_bool",
    "unknown_choice",
]

NORMS = ("linf", "l2")
#: The seeds torch's generators take (``torch.manual_seed``): 64-bit; a negative one from -2**63.
SEED_RANGE = (-(2**63), 2**64 - 1)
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


def _finite_float(name: str, value: Any, bound: str) -> float:
    """``value`` as a finite float; the messages name ``bound`` (``"> 0"``, ``">= 0"``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"Expected argument `{name}` to be a float {bound}, but got {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise ConfigError(
            f"Expected argument `{name}` to be a finite float {bound}, but got {value}"
        )
    return out


def check_positive_float(name: str, value: Any) -> float:
    """``value`` as a finite float > 0.

    Raises:
        ConfigError: naming ``name``.
    """
    out = _finite_float(name, value, "> 0")
    if out <= 0.0:
        raise ConfigError(f"Expected argument `{name}` to be a finite float > 0, but got {value}")
    return out


def check_nonnegative_float(name: str, value: Any) -> float:
    """``value`` as a finite float >= 0 (a weight, a standard deviation ...).

    Raises:
        ConfigError: naming ``name``.
    """
    out = _finite_float(name, value, ">= 0")
    if out < 0.0:
        raise ConfigError(f"Expected argument `{name}` to be a finite float >= 0, but got {value}")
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


def check_seed(name: str, value: Any, *, minimum: int = SEED_RANGE[0]) -> int:
    """``value`` as a seed: an int (not a bool) in ``[minimum, 2**64 - 1]``, the range of
    torch's generators (a larger one is refused here, not by ``torch.manual_seed`` later).

    Raises:
        ConfigError: naming ``name`` and the value.
    """
    value = check_int(name, value, minimum=max(minimum, SEED_RANGE[0]))
    if value > SEED_RANGE[1]:
        raise ConfigError(
            f"Expected argument `{name}` to be an int <= 2**64 - 1 (a 64-bit seed), but got {value}"
        )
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


# ----------------------------------------------------------------------------------------
# Floats, strings, and declarative (pydantic) configurations in the same style.

__all__ += ["check_float", "check_str", "config_errors", "field_check"]

_T = TypeVar("_T")

#: How pydantic's own type errors read in words (for fields without a robustseg check).
_TYPE_WORDS = {
    "bool_type": "a bool",
    "dict_type": "a table",
    "float_type": "a float",
    "int_type": "an int",
    "list_type": "a list",
    "string_type": "a string",
    "tuple_type": "a list",
}


def check_float(
    name: str, value: Any, *, low: float | None = None, high: float | None = None
) -> float:
    """``value`` as a finite float (an int is fine, a bool is not) in ``[low, high]``.

    Args:
        name: the argument's name, for the message.
        value: the value to check.
        low: the smallest accepted value (``None``: no lower bound).
        high: the largest accepted value (``None``: no upper bound).

    Returns:
        ``float(value)``.

    Raises:
        ConfigError: naming ``name`` and the accepted range.
    """
    bounds = ""
    if low is not None and high is not None:
        bounds = f" in [{low:g}, {high:g}]"
    elif low is not None:
        bounds = f" >= {low:g}"
    elif high is not None:
        bounds = f" <= {high:g}"
    number = not isinstance(value, bool) and isinstance(value, (int, float))
    out = float(value) if number else math.nan
    inside = (low is None or out >= low) and (high is None or out <= high)
    if not (math.isfinite(out) and inside):
        raise ConfigError(
            f"Expected argument `{name}` to be a finite float{bounds}, but got {value!r}"
        )
    return out


def check_str(name: str, value: Any, *, empty: bool = False) -> str:
    """``value`` as a string, non-empty unless ``empty``.

    Raises:
        ConfigError: naming ``name``.
    """
    if not isinstance(value, str):
        raise ConfigError(f"Expected argument `{name}` to be a string, but got {value!r}")
    if not value and not empty:
        raise ConfigError(f"Expected argument `{name}` to be a non-empty string, but got ''")
    return value


def field_check(check: Callable[..., Any], *, optional: bool = False, **options: Any) -> Any:
    """A pydantic validator that runs ``check(field_name, value, **options)`` on a field.

    It declares a field's check in the house style, with the house's messages::

        epochs: Annotated[int, field_check(check_int, minimum=1)] = 50

    Args:
        check: one of this module's checks (called with the field's name and the value; its
            return value becomes the field's value), or any function of that shape.
        optional: let ``None`` through unchecked.
        options: keyword arguments for ``check``.

    Returns:
        A ``pydantic.PlainValidator`` for ``typing.Annotated``.
    """
    from pydantic import PlainValidator

    def validate(value: Any, info: Any) -> Any:
        if optional and value is None:
            return None
        return check(info.field_name, value, **options)

    return PlainValidator(validate)


def config_errors(what: str) -> Callable[[type[_T]], type[_T]]:
    """Class decorator: a pydantic dataclass raises one ConfigError instead of ValidationError.

    Put it above ``@pydantic.dataclasses.dataclass(...)`` (with ``extra="forbid"``). A check
    that raised a ConfigError (see :func:`field_check`) is re-raised as it was; an unknown
    key reads "Unknown <what> `batchsize`. Did you mean `batch_size`?"; pydantic's own type
    errors read "Expected argument `device` to be a string, but got 3". Several errors are
    joined into one message.

    Args:
        what: how a key is called in messages, e.g. ``"TrainConfig argument"``.

    Returns:
        The decorator (it returns the class it is given, with a wrapped ``__init__``).
    """

    def decorate(cls: type[_T]) -> type[_T]:
        from pydantic import ValidationError

        init = cls.__init__
        names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]

        @functools.wraps(init)
        def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
            try:
                init(self, *args, **kwargs)
            except ValidationError as exc:
                # Unknown keys first: a typo explains the errors that may follow it.
                found = sorted(
                    exc.errors(), key=lambda e: e["type"] != "unexpected_keyword_argument"
                )
                errors = [_pydantic_error(e, what, names) for e in found]
                message = "; ".join(dict.fromkeys(e.message for e in errors))
                raise ConfigError(message, hint=errors[0].hint) from None

        cls.__init__ = __init__  # type: ignore[method-assign]
        return cls

    return decorate


def _pydantic_error(error: Any, what: str, names: Sequence[str]) -> ConfigError:
    key = ".".join(str(part) for part in error["loc"])
    cause = error.get("ctx", {}).get("error")
    if isinstance(cause, ConfigError):
        return cause
    if error["type"] == "unexpected_keyword_argument":
        close = close_names(key, names, n=1)
        more = f" Did you mean `{close[0]}`?" if close else ""
        return ConfigError(f"Unknown {what} `{key}`.{more}", hint=f"known keys: {', '.join(names)}")
    words = _TYPE_WORDS.get(error["type"])
    if words is not None:
        return ConfigError(f"Expected argument `{key}` to be {words}, but got {error['input']!r}")
    return ConfigError(f"Invalid {what} `{key}`: {error['msg']} (got {error.get('input')!r})")
