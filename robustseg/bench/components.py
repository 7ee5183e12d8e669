"""The components of a bench grid: a registry name with its arguments, and how lists of
them are read from a config (names, comma-separated text, or tables with sweeps).

Example:
    >>> swept = {"name": "hidden-at", "sweep": {"lam": [0.1, 1]}}
    >>> specs = parse_component_list([swept], "defenses")
    >>> [spec.display for spec in specs]
    ['hidden-at(lam=0.1)', 'hidden-at(lam=1)']
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from robustseg.errors import ConfigError

__all__ = ["ComponentSpec", "parse_component_list"]


@dataclass(frozen=True)
class ComponentSpec:
    """One model, defense or attack of the grid: a registry name and its arguments.

    Attributes:
        name: the registry name (``"hidden-at"``).
        args: keyword arguments for ``REGISTRY.create``.
        label: how it is shown in reports; defaults to the name plus swept arguments.
    """

    name: str
    args: Mapping[str, Any] = field(default_factory=dict)
    label: str = ""

    @property
    def display(self) -> str:
        """The label, or the name when no label is set."""
        return self.label or self.name

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable form."""
        return {"name": self.name, "args": dict(self.args), "label": self.display}


def _format_value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)):
        return "+".join(_format_value(v) for v in value)
    return str(value)


def _expand_sweep(name: str, args: Mapping[str, Any], sweep: Mapping[str, Any], label: str) -> list:
    if not sweep:
        return [ComponentSpec(name, dict(args), label)]
    keys = list(sweep)
    for key in keys:
        if not isinstance(sweep[key], list) or not sweep[key]:
            raise ConfigError(
                f"Expected `sweep.{key}` of '{name}' to be a non-empty list, but got {sweep[key]!r}"
            )
    specs = []
    for values in itertools.product(*(sweep[k] for k in keys)):
        swept = dict(zip(keys, values, strict=True))
        suffix = ",".join(f"{k}={_format_value(v)}" for k, v in swept.items())
        specs.append(ComponentSpec(name, {**args, **swept}, f"{label or name}({suffix})"))
    return specs


def _parse_component(item: Any, what: str) -> list[ComponentSpec]:
    if isinstance(item, str):
        return [ComponentSpec(item)]
    if isinstance(item, ComponentSpec):
        return [item]
    if not isinstance(item, Mapping):
        raise ConfigError(
            f"Expected each entry of `{what}` to be a name or a table, but got {item!r}"
        )
    unknown = set(item) - {"name", "args", "label", "sweep"}
    if unknown:
        raise ConfigError(
            f"Unknown key `{sorted(unknown)[0]}` in an entry of `{what}`",
            hint="entries take: name, args, label, sweep",
        )
    if "name" not in item or not isinstance(item["name"], str):
        raise ConfigError(f"Expected each entry of `{what}` to have a string `name`, got {item!r}")
    args = item.get("args", {})
    sweep = item.get("sweep", {})
    if not isinstance(args, Mapping) or not isinstance(sweep, Mapping):
        raise ConfigError(f"Expected `args` and `sweep` of '{item['name']}' to be tables")
    label = str(item.get("label", ""))
    # A label equal to the name is the default; keep specs comparable after a round trip.
    return _expand_sweep(item["name"], args, sweep, "" if label == item["name"] else label)


def parse_component_list(value: Any, what: str) -> tuple[ComponentSpec, ...]:
    """Parse ``models``/``defenses``/``attacks``: a comma list, names, or tables.

    Args:
        value: comma-separated names, or a list of names, specs and tables (``name``,
            ``args``, ``label``, ``sweep``: one spec per swept value).
        what: the config key, named in errors.

    Returns:
        The specs, in order.

    Raises:
        ConfigError: an empty list, a bad entry, or two entries with the same label.
    """
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    if not isinstance(value, (list, tuple)) or not value:
        raise ConfigError(f"Expected `{what}` to be a non-empty list, but got {value!r}")
    specs = [spec for item in value for spec in _parse_component(item, what)]
    labels = [s.display for s in specs]
    duplicates = sorted({x for x in labels if labels.count(x) > 1})
    if duplicates:
        raise ConfigError(
            f"Duplicate entry '{duplicates[0]}' in `{what}`",
            hint="give one of them a distinct `label`",
        )
    return tuple(specs)
