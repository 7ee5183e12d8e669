"""The checks of bench config values: each parses one key's value (from TOML, flags or
Python) into its stored form, or raises a :class:`~robustseg.errors.ConfigError` naming the
key. :class:`~robustseg.bench.config.BenchConfig` runs them on every field.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from robustseg.bench.components import ComponentSpec, parse_component_list
from robustseg.engine.config import TrainConfig
from robustseg.errors import ConfigError
from robustseg.validation import check_eps, check_positive_int, check_str, close_names

__all__ = [
    "parse_components",
    "parse_corruptions",
    "parse_eps",
    "parse_image_size",
    "parse_max_memory",
    "parse_out",
    "parse_patch_areas",
    "parse_severities",
    "parse_table",
    "parse_train",
    "parse_val_fraction",
]


def parse_eps(name: str, value: Any) -> tuple[float, ...]:
    """``eps``: budgets in [0, 1] (a list, one number or comma-separated text), sorted,
    without repeats.

    Raises:
        ConfigError: not numbers, none, or one outside [0, 1].
    """
    if isinstance(value, str):
        try:
            value = [float(v) for v in value.split(",") if v.strip()]
        except ValueError:
            raise ConfigError(
                f"Expected `{name}` to be a comma-separated list of numbers, but got '{value}'"
            ) from None
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value]
    if not isinstance(value, (list, tuple)) or not value:
        raise ConfigError(f"Expected `{name}` to be a non-empty list of floats, but got {value!r}")
    return tuple(sorted({check_eps(v, norm="linf") for v in value}))


def _number_list(name: str, value: Any, what: str) -> list[Any]:
    """``value`` as a list: a comma-separated text, one number, or a list/tuple."""
    if isinstance(value, str):
        parts = [v.strip() for v in value.split(",") if v.strip()]
        try:
            return [float(v) if what == "float" else int(v) for v in parts]
        except ValueError:
            raise ConfigError(
                f"Expected `{name}` to be a comma-separated list of {what}s, but got '{value}'"
            ) from None
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return [value]
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"Expected `{name}` to be a list of {what}s, but got {value!r}")
    return list(value)


def parse_patch_areas(name: str, value: Any) -> tuple[float, ...]:
    """``patch_areas``: fractions of the image in (0, 1), sorted, without repeats."""
    areas = []
    for area in _number_list(name, value, "float"):
        if isinstance(area, bool) or not isinstance(area, (int, float)) or not 0 < area < 1:
            raise ConfigError(
                f"Expected each of `{name}` to be a float in (0, 1), but got {area!r}",
                hint="an area is the fraction of the image a patch covers: 0.05 for 5 %",
            )
        areas.append(float(area))
    return tuple(sorted(set(areas)))


def parse_severities(name: str, value: Any) -> tuple[int, ...]:
    """``severities``: ints in 1..5, sorted, without repeats, at least one."""
    from robustseg.corruptions.base import check_severity

    severities = _number_list(name, value, "int")
    if not severities:
        raise ConfigError(f"Expected `{name}` to list at least one of 1..5, but got none")
    try:
        return tuple(sorted({check_severity(s) for s in severities}))
    except ConfigError as exc:
        raise ConfigError(f"`{name}`: {exc.message}", hint="severities run from 1 to 5") from None


def parse_corruptions(name: str, value: Any) -> tuple[str, ...]:
    """``corruptions``: CORRUPTIONS names, ``"common"`` (the 15 of the -C benchmarks) and
    ``"robot"`` (every ``robot:*`` one) expanded, in order, without repeats. The names are
    checked when the grid is prepared, as attack names are
    (:func:`robustseg.bench.families.check_threats`)."""
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"Expected `{name}` to be a list of corruption names, but got {value!r}")
    if not value:
        return ()
    from robustseg.corruptions.common import COMMON
    from robustseg.registry import CORRUPTIONS

    names: list[str] = []
    for item in value:
        if item == "common":
            names += COMMON
        elif item == "robot":
            names += [n for n in CORRUPTIONS.list() if n.startswith("robot:")]
        else:
            names.append(item)
    return tuple(dict.fromkeys(names))


def parse_components(name: str, value: Any) -> tuple[ComponentSpec, ...]:
    """``models`` / ``defenses`` / ``attacks`` (:func:`parse_component_list`)."""
    return parse_component_list(value, name)


def parse_out(name: str, value: Any) -> Path:
    """``out``: a path (or text)."""
    if isinstance(value, Path):
        return value
    return Path(check_str(name, value))


def parse_image_size(name: str, value: Any) -> int | tuple[int, int] | str:
    """``image_size``: a side or ``[H, W]`` in [16, 4096], or ``"native"``.

    Raises:
        ConfigError: any other value.
    """
    if isinstance(value, str) and value.strip().lower() == "native":
        return "native"  # every image at its own size (mixed sizes are batched by size)
    if isinstance(value, (list, tuple)) and len(value) == 2:
        return (
            check_positive_int(value[0], name, low=16, high=4096),
            check_positive_int(value[1], name, low=16, high=4096),
        )
    if isinstance(value, (list, tuple)):
        raise ConfigError(f"Expected `{name}` to be an int or [H, W], but got {list(value)!r}")
    return check_positive_int(value, name, low=16, high=4096)


def parse_val_fraction(name: str, value: Any) -> float:
    """``val_fraction``: a float in [0, 1).

    Raises:
        ConfigError: any other value.
    """
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value < 1:
        raise ConfigError(f"Expected `{name}` to be a float in [0, 1), but got {value!r}")
    return float(value)


def parse_max_memory(name: str, value: Any) -> int | str | None:
    """``max_memory`` as given (bytes or text like ``"4GiB"``), checked to be a size."""
    from robustseg.engine.microbatch import parse_memory

    parse_memory(value, name)
    return value


def parse_table(name: str, value: Any) -> dict[str, Any]:
    """A table (``dataset_args``), as a dict.

    Raises:
        ConfigError: not a mapping.
    """
    if not isinstance(value, Mapping):
        raise ConfigError(f"Expected `{name}` to be a table, but got {value!r}")
    return dict(value)


_TRAIN_KEYS = [f.name for f in dataclasses.fields(TrainConfig)]


def parse_train(name: str, value: Any) -> dict[str, Any]:
    """The ``[train]`` table, checked as TrainConfig fields (values normalised, e.g. "no")."""
    table = parse_table(name, value)
    for key in table:
        if key not in _TRAIN_KEYS:
            close = close_names(str(key), _TRAIN_KEYS, n=1)
            more = f" Did you mean `{close[0]}`?" if close else ""
            raise ConfigError(
                f"[{name}] unknown key `{key}`.{more}",
                hint=f"[{name}] takes TrainConfig fields: {', '.join(_TRAIN_KEYS)}",
            )
    try:
        checked = TrainConfig(**table)
    except ConfigError as exc:
        raise ConfigError(f"[{name}] {exc.message}", hint=exc.hint) from None
    return {key: getattr(checked, key) for key in table}
