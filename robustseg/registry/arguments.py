"""Keyword arguments checked against a component's signature before it is created.

Arguments from a TOML file or the command line arrive as text: booleans are parsed
strictly (``"false"`` means False, ``"nope"`` is an error) and an unknown argument is an
error naming the closest accepted one.
"""

from __future__ import annotations

import difflib
import inspect
import re
from collections.abc import Callable, Iterable
from typing import Any, Union

from robustseg.errors import ConfigError
from robustseg.validation import parse_bool

__all__ = ["bool_annotation", "check_arguments"]


def bool_annotation(annotation: Any) -> tuple[bool, bool]:
    """``(is a boolean, may be None)`` for a parameter annotated ``bool`` or ``bool | None``.

    Args:
        annotation: the annotation, a type or a string (``from __future__ import
            annotations``), quoted or not.

    Returns:
        Whether it is a boolean, and whether ``None`` is allowed too.

    Example:
        >>> bool_annotation("bool | None")
        (True, True)
    """
    if isinstance(annotation, str):
        annotation = annotation.strip().strip("'\"")  # also a quoted annotation
        text = annotation.replace("Optional[", "").replace("Union[", "").replace("]", "")
        names = {part.strip() for part in re.split(r"[|,]", text)}
        if annotation.startswith("Optional["):
            names.add("None")
    elif annotation is bool:
        names = {"bool"}
    elif getattr(annotation, "__origin__", None) in (Union, None):  # X | Y, Optional[X]
        args = getattr(annotation, "__args__", None) or ()
        names = {"None" if a is type(None) else "bool" if a is bool else "?" for a in args}
    else:
        names = set()
    return names - {"None"} == {"bool"}, "None" in names


def _parse_bools(
    params: Iterable[inspect.Parameter], kwargs: dict[str, Any], what: str
) -> dict[str, Any]:
    parsed = dict(kwargs)
    for param in params:
        if param.name not in parsed:
            continue
        is_bool, optional = bool_annotation(param.annotation)
        if param.annotation is inspect.Parameter.empty:  # unannotated: a bool default says so
            is_bool, optional = isinstance(param.default, bool), False
        if not is_bool or (optional and parsed[param.name] is None):
            continue
        try:
            parsed[param.name] = parse_bool(param.name, parsed[param.name])
        except ConfigError as exc:
            raise ConfigError(f"Invalid argument for {what}: {exc.message}") from None
    return parsed


def check_arguments(
    factory: Callable[..., Any], kwargs: dict[str, Any], *, what: str
) -> dict[str, Any]:
    """Check ``kwargs`` against ``factory``'s signature before calling it.

    Args:
        factory: the class or function the arguments are for.
        kwargs: the keyword arguments, as given (for example parsed from TOML or the CLI).
        what: how messages name the component, e.g. ``"dataset 'folder'"``.

    Returns:
        The arguments to call ``factory`` with: ``kwargs`` with every argument annotated
        ``bool`` (or ``bool | None``), or unannotated with a bool default, parsed strictly
        (true/false, 1/0, yes/no, on/off).

    Raises:
        ConfigError: an unknown or missing argument, naming it and listing the accepted ones;
            a boolean argument whose value is not a boolean, naming the component, the
            argument and the value.
    """
    try:
        signature = inspect.signature(factory)
    except (TypeError, ValueError):
        return dict(kwargs)
    params = list(signature.parameters.values())
    parsed = _parse_bools(params, kwargs, what)
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return parsed
    accepted = [
        p.name
        for p in params
        if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    ]
    unknown = [k for k in kwargs if k not in accepted]
    if unknown:
        key = unknown[0]
        close = difflib.get_close_matches(key, accepted, n=1)
        more = f" Did you mean `{close[0]}`?" if close else ""
        raise ConfigError(
            f"Unknown argument `{key}` for {what}.{more}",
            hint=f"accepted arguments: {', '.join(accepted) or '(none)'}",
        )
    try:
        signature.bind(**parsed)
    except TypeError as exc:
        raise ConfigError(f"Invalid arguments for {what}: {exc}") from None
    return parsed
