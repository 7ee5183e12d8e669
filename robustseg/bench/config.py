"""The bench configuration: what to train, attack and report, from TOML, flags or Python.

A TOML config names everything at the top level; every key is optional (the defaults are
the default ``robustseg bench`` run)::

    out = "robustseg-runs/paper-camvid"
    dataset = "camvid"
    data_root = "../shared/data/camvid"
    image_size = 96
    eps = [0, 0.005, 0.01, 0.05]
    epochs = 8
    seed = 0

    [dataset_args]
    mode = "binary"

    [train]              # robustseg.engine.TrainConfig fields
    batch_size = 16
    lr = 0.01

    [[models]]
    name = "segformer"
    args = { variant = "b0" }

    [[defenses]]
    name = "hidden-at"
    args = { layers = ["encoder.stage4"] }
    sweep = { lam = [0.1, 1, 10] }   # one row per value

    [[attacks]]
    name = "pgd"
    args = { steps = 10 }

``models``, ``defenses`` and ``attacks`` may also be plain lists of names. See
docs/bench.md for every key.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from pydantic import ConfigDict
from pydantic import dataclasses as pydantic_dataclasses

from robustseg.engine.config import TrainConfig
from robustseg.errors import ConfigError
from robustseg.validation import (
    check_eps,
    check_int,
    check_positive_int,
    check_str,
    close_names,
    config_errors,
    field_check,
    parse_bool,
)

__all__ = [
    "CORRUPTION_GROUPS",
    "DEFAULT_EPS",
    "LATER_KEYS",
    "BenchConfig",
    "ComponentSpec",
    "load_config",
    "parse_component_list",
    "quick_config",
    "quick_keeps",
]

DEFAULT_EPS = (0.0, 0.005, 0.01, 0.02, 0.05)
#: Keys added after results directories existed, with their defaults: left out of
#: :meth:`BenchConfig.to_dict` at their defaults, so older directories keep their config
#: hash (and bench.json / results.json their config).
LATER_KEYS: dict[str, Any] = {
    "strong": False,
    "strong_steps": None,
    "diagnostics": None,
    "patch_areas": (),
    "corruptions": (),
    "severities": (1, 2, 3, 4, 5),
}
#: The corruption groups ``corruptions`` accepts besides single names.
CORRUPTION_GROUPS = ("common", "robot")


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
    """Parse ``models``/``defenses``/``attacks``: a comma list, names, or tables."""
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


def _parse_eps(name: str, value: Any) -> tuple[float, ...]:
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


def _parse_patch_areas(name: str, value: Any) -> tuple[float, ...]:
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


def _parse_severities(name: str, value: Any) -> tuple[int, ...]:
    """``severities``: ints in 1..5, sorted, without repeats, at least one."""
    from robustseg.corruptions.base import check_severity

    severities = _number_list(name, value, "int")
    if not severities:
        raise ConfigError(f"Expected `{name}` to list at least one of 1..5, but got none")
    try:
        return tuple(sorted({check_severity(s) for s in severities}))
    except ConfigError as exc:
        raise ConfigError(f"`{name}`: {exc.message}", hint="severities run from 1 to 5") from None


def _parse_corruptions(name: str, value: Any) -> tuple[str, ...]:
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


def _parse_components(name: str, value: Any) -> tuple[ComponentSpec, ...]:
    return parse_component_list(value, name)


def _parse_out(name: str, value: Any) -> Path:
    if isinstance(value, Path):
        return value
    return Path(check_str(name, value))


def _parse_image_size(name: str, value: Any) -> int | tuple[int, int] | str:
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


def _parse_val_fraction(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value < 1:
        raise ConfigError(f"Expected `{name}` to be a float in [0, 1), but got {value!r}")
    return float(value)


def _parse_max_memory(name: str, value: Any) -> int | str | None:
    """``max_memory`` as given (bytes or text like ``"4GiB"``), checked to be a size."""
    from robustseg.engine.microbatch import parse_memory

    parse_memory(value, name)
    return value


def _parse_table(name: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        raise ConfigError(f"Expected `{name}` to be a table, but got {value!r}")
    return dict(value)


_TRAIN_KEYS = [f.name for f in dataclasses.fields(TrainConfig)]


def _parse_train(name: str, value: Any) -> dict[str, Any]:
    """The ``[train]`` table, checked as TrainConfig fields (values normalised, e.g. "no")."""
    table = _parse_table(name, value)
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


_Components = Annotated[tuple[ComponentSpec, ...], field_check(_parse_components)]
_Name = Annotated[str, field_check(check_str)]
_Count = Annotated[int, field_check(check_int, minimum=1)]
_Limit = Annotated[int, field_check(check_int, minimum=0)]


@config_errors("bench config key")
@pydantic_dataclasses.dataclass(
    frozen=True, config=ConfigDict(extra="forbid", strict=True, arbitrary_types_allowed=True)
)
class BenchConfig:
    """Everything that defines a bench run (see the module docstring for the TOML form).

    A pydantic dataclass: every field is checked when the config is made, by
    :func:`dataclasses.replace` and by :func:`from_mapping` (unknown keys are refused with
    the closest known key; numbers are not parsed from strings, except ``models``,
    ``defenses``, ``attacks`` and ``eps`` which also take comma-separated text).

    Attributes:
        out: output directory (reports, cache of checkpoints and cells).
        dataset: DATASETS name; ``dataset_args`` are passed to every split.
        data_root: the dataset's ``root`` (for datasets that read files).
        image_size: side (or ``[H, W]``) every image is resized to, in [16, 4096], or
            ``"native"`` (each image's own size).
        train_split, val_split, test_split: split names; ``val_split`` may be empty.
        val_fraction: for a dataset without ``val_split``: the share of the training split
            held out for validation (by scene, seeded by ``seed``); 0 trains without one.
        max_train_items, max_test_items: use only the first N items (0 = all).
        models, defenses, attacks: the grid.
        eps: the budgets, in pixel space; 0 is the clean score.
        epochs: training epochs (early stopping may end sooner).
        train: further ``robustseg.engine.TrainConfig`` fields (batch_size, lr, ...),
            checked as such.
        eval_batch_size: batch size of evaluation.
        max_memory: device memory budget of evaluation (bytes or text like ``"4GiB"``):
            each batch runs as micro-batches that fit it. It does not change any score, so
            it is no part of the config hash or of any cache key.
        device: ``auto``, ``cpu``, ``cuda``, ``cuda:1``...
        seed: seeds data, initialisation, training and attacks.
        strong: the strong evaluation: every training is also attacked with ``sea`` (and,
            with adv-lib installed and at least 3 classes, the supported ``advlib:*``
            entries), so the ``worst-case`` row covers them (see
            :mod:`robustseg.bench.strong`).
        strong_steps: the iterations of each of SEA's runs under ``strong`` (``None``:
            sea's own default).
        diagnostics: run the gradient-masking diagnostics
            (:mod:`robustseg.bench.diagnostics`); ``None`` (default) runs them with
            ``strong``.
        patch_areas: the columns of every patch attack (``patch``, or a fitted attack
            that takes ``area``): each is fitted and evaluated once per area, a fraction of
            the image in (0, 1); a patch attack needs at least one (its ``args`` may not
            set ``area`` or ``patch_size``).
        corruptions: CORRUPTIONS names evaluated at every ``severities`` value; ``"common"``
            stands for the 15 common corruptions, ``"robot"`` for the ``robot:*`` ones (names
            are checked when the grid is prepared, as attack names are).
        severities: the corruption severities, in 1..5 (default all five).

    Raises:
        ConfigError: an unknown key or a bad value, naming the key.
    """

    out: Annotated[Path, field_check(_parse_out)] = Path("robustseg-runs/default")
    dataset: _Name = "synthetic-indoor"
    dataset_args: Annotated[Mapping[str, Any], field_check(_parse_table)] = field(
        default_factory=dict
    )
    data_root: Annotated[str | None, field_check(check_str, optional=True)] = None
    image_size: Annotated[int | tuple[int, int] | str, field_check(_parse_image_size)] = 64
    train_split: _Name = "train"
    val_split: Annotated[str, field_check(check_str, empty=True)] = "val"
    val_fraction: Annotated[float, field_check(_parse_val_fraction)] = 0.1
    test_split: _Name = "test"
    max_train_items: _Limit = 0
    max_test_items: _Limit = 0
    # SegFormer-B0 (3.7 M parameters) at 64 px: CPU-sized, and big enough to be as vulnerable
    # as the paper's models (the 0.1 M-parameter "tiny" variant barely reacts to eps 0.01).
    models: _Components = (ComponentSpec("segformer", {"variant": "b0"}),)
    defenses: _Components = tuple(ComponentSpec(n) for n in ("none", "at", "mixed-at", "hidden-at"))
    attacks: _Components = (ComponentSpec("pgd", {"steps": 10}),)
    eps: Annotated[tuple[float, ...], field_check(_parse_eps)] = DEFAULT_EPS
    epochs: _Count = 5
    train: Annotated[Mapping[str, Any], field_check(_parse_train)] = field(default_factory=dict)
    eval_batch_size: _Count = 32
    max_memory: Annotated[int | str | None, field_check(_parse_max_memory)] = None
    device: _Name = "auto"
    seed: _Limit = 0
    strong: Annotated[bool, field_check(parse_bool)] = False
    strong_steps: Annotated[int | None, field_check(check_int, optional=True, minimum=1)] = None
    diagnostics: Annotated[bool | None, field_check(parse_bool, optional=True)] = None
    patch_areas: Annotated[tuple[float, ...], field_check(_parse_patch_areas)] = ()
    corruptions: Annotated[tuple[str, ...], field_check(_parse_corruptions)] = ()
    severities: Annotated[tuple[int, ...], field_check(_parse_severities)] = (1, 2, 3, 4, 5)

    @property
    def runs_diagnostics(self) -> bool:
        """Whether the gradient-masking diagnostics run: ``diagnostics``, else ``strong``."""
        return self.strong if self.diagnostics is None else self.diagnostics

    def with_overrides(self, **overrides: Any) -> BenchConfig:
        """A copy with some keys replaced (values parsed as in a TOML file)."""
        return from_mapping(overrides, base=self)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable form that :func:`from_mapping` reads back: every field, but
        the :data:`LATER_KEYS` at their defaults (so the form, and the config hash, of a
        config that does not set them is what it was before they existed)."""
        return {
            f.name: _plain(getattr(self, f.name))
            for f in dataclasses.fields(self)
            if not (f.name in LATER_KEYS and getattr(self, f.name) == LATER_KEYS[f.name])
        }

    def to_json(self) -> str:
        """Canonical JSON (sorted keys) of :meth:`to_dict`."""
        return json.dumps(self.to_dict(), sort_keys=True)


def _plain(value: Any) -> Any:
    """A field's value in TOML/JSON terms: paths as text, tuples as lists, specs as tables."""
    if isinstance(value, ComponentSpec):
        return value.to_dict()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return dict(value)
    return value


def from_mapping(data: Mapping[str, Any], *, base: BenchConfig | None = None) -> BenchConfig:
    """Build a config from a mapping (a parsed TOML file, or flags), on top of ``base``.

    A ``None`` value leaves the key as in ``base`` (except ``data_root``, where it means none).

    Raises:
        ConfigError: unknown keys (with the closest known key), wrong types or values.
    """
    values = {k: v for k, v in data.items() if v is not None or k == "data_root"}
    return dataclasses.replace(base or BenchConfig(), **values)


def _read_toml(file: Path) -> dict[str, Any]:
    try:
        text = file.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"Bench config file {file} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"Cannot read bench config file {file}: {exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"Bench config file {file} is not valid TOML: {exc}") from None


def load_config(path: str | Path, overrides: Mapping[str, Any] | None = None) -> BenchConfig:
    """Read a TOML bench config, then apply ``overrides`` (CLI flags) on top.

    Relative ``data_root`` and ``out`` are taken relative to the current directory.

    Raises:
        ConfigError: the file is missing, is not valid TOML, or holds invalid keys/values
            (the message starts with the file's name).
    """
    file = Path(path)
    data = _read_toml(file)
    try:
        config = from_mapping(data)
        return from_mapping(dict(overrides or {}), base=config) if overrides else config
    except ConfigError as exc:
        raise ConfigError(f"{file}: {exc.message}", hint=exc.hint) from None


# What ``--quick`` sets: the size of the run (always) ...
_QUICK_SIZE: dict[str, Any] = {
    "image_size": 48,
    "max_train_items": 64,
    "max_test_items": 32,
    "epochs": 2,
}
# ... and what is measured, where the config keeps the defaults.
_QUICK_MEASURE: dict[str, Any] = {
    "attacks": (ComponentSpec("pgd", {"steps": 3}),),
    "eps": (0.0, 0.01, 0.03),
}


def quick_config(base: BenchConfig | None = None) -> BenchConfig:
    """The ``--quick`` preset: a real but small run of ``base`` (default: the default run).

    The size of the run is always the preset's: 48 px, 64 training and 32 test images,
    2 epochs. What is measured is the preset's (PGD with 3 steps at eps 0, 0.01, 0.03) only
    where ``base`` keeps the default ``attacks`` / ``eps``: attacks and eps a config names
    are kept, and still checked (an invalid attack argument is still an error).

    Args:
        base: the config to shrink; ``None`` is the default run, written to
            ``robustseg-runs/quick``.

    Returns:
        The small config.
    """
    config = base or BenchConfig(out=Path("robustseg-runs/quick"))
    kept = quick_keeps(config)
    measure = {k: v for k, v in _QUICK_MEASURE.items() if k not in kept}
    return dataclasses.replace(config, **_QUICK_SIZE, **measure)


def quick_keeps(config: BenchConfig) -> list[str]:
    """The keys ``--quick`` keeps from ``config``: ``attacks``, ``eps`` if not the defaults."""
    defaults = BenchConfig()
    return [k for k in _QUICK_MEASURE if getattr(config, k) != getattr(defaults, k)]
