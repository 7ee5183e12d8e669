"""Option parsing shared by the CLI commands: ``key=value`` assignments, image sizes, eps lists.

Every command spells ``--image-size`` the same way (:data:`IMAGE_SIZE_HELP`) and parses it
with :func:`parse_image_size`; repeated ``--*-arg key=value`` options go through
:func:`parse_assignments`. The ``*Option`` aliases are the typer declarations that several
commands share, so the same option reads the same everywhere.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Annotated, Any

import typer

from robustseg.errors import ConfigError

__all__ = [
    "IMAGE_SIZE_HELP",
    "AttackArgOption",
    "DataRootOption",
    "DatasetArgOption",
    "DeviceOption",
    "ImageSizeOption",
    "NoProgressOption",
    "SplitOption",
    "StepsOption",
    "TargetOption",
    "check_count",
    "dataset_overrides",
    "model_args",
    "parse_assignments",
    "parse_attack_args",
    "parse_eps",
    "parse_image_size",
]

#: The help text of ``--image-size`` in every command.
IMAGE_SIZE_HELP = (
    "Resize images to SIDE or HxW pixels (e.g. 64 or 48x64), or 'native' to keep each "
    "image's own size (mixed sizes are batched by size)."
)

#: The model of ``attack`` and ``certify``: a checkpoint, or a fresh ``--model``.
CheckpointOption = Annotated[
    Path | None, typer.Option(help="Model checkpoint (.safetensors); otherwise a fresh --model.")
]
FreshModelOption = Annotated[str, typer.Option(help="MODELS name of a fresh model.")]
ModelArgOption = Annotated[
    list[str] | None,
    typer.Option("--model-arg", help="Fresh-model argument key=value, e.g. variant=tiny."),
]
CheckpointDatasetOption = Annotated[
    str | None,
    typer.Option(
        help="DATASETS name (default: the checkpoint's training data, else synthetic-indoor)."
    ),
]
DataRootOption = Annotated[str | None, typer.Option(help="Dataset root directory.")]
DatasetArgOption = Annotated[
    list[str] | None, typer.Option("--dataset-arg", help="Dataset argument key=value.")
]
ImageSizeOption = Annotated[str | None, typer.Option("--image-size", help=IMAGE_SIZE_HELP)]
DeviceOption = Annotated[str, typer.Option(help="auto, cpu, cuda, cuda:N.")]
NoProgressOption = Annotated[bool, typer.Option("--no-progress", help="No progress bars.")]
SplitOption = Annotated[str, typer.Option(help="Dataset split.")]
AttackArgOption = Annotated[
    list[str] | None,
    typer.Option(
        "--attack-arg",
        help="Attack argument key=value, e.g. norm=l2 (eps, steps, seed, target: own options).",
    ),
]
StepsOption = Annotated[int | None, typer.Option(help="Attack iterations (iterative attacks).")]
TargetOption = Annotated[
    str | None, typer.Option(help="Targeted goal: obstacle-to-free or free-to-obstacle.")
]

#: Attack arguments that have their own option, and that option.
_ATTACK_OPTIONS = {"eps": "--eps", "seed": "--seed", "steps": "--steps", "target": "--target"}

#: ``--image-size native``: every image at its own size (robustseg.datasets.transforms.NATIVE).
_NATIVE = "native"
_SIZE = re.compile(r"^\s*(\d+)\s*(?:[xX]\s*(\d+)\s*)?$")


def _parse_value(text: str) -> Any:
    """A JSON literal when ``text`` parses as one, else the text itself."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_assignments(items: list[str] | None, *, option: str) -> dict[str, Any]:
    """Parse repeated ``key=value`` options; values are JSON when they parse, else strings.

    ``variant=tiny`` -> ``"tiny"``, ``lam=1`` -> ``1``, ``layers=["a","b"]`` -> a list,
    ``detach_clean=true`` -> ``True``, ``layers={"encoder.stage4": 2}`` -> a dict. A string
    such as ``"no"`` stays a string: the component that takes the argument decides whether it
    is a valid boolean.

    Args:
        items: the option's values as typed, or ``None``.
        option: the option's name, for error messages (e.g. ``"--model-arg"``).

    Returns:
        The assignments in order; a repeated key keeps its last value.

    Raises:
        ConfigError: an item without ``=`` or with an empty key, naming the option.
    """
    parsed: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(
                f"Expected `{option}` as key=value, but got {item!r}",
                hint=f"e.g. {option} variant=tiny (values are parsed as JSON when possible)",
            )
        parsed[key] = _parse_value(value.strip())
    return parsed


def parse_image_size(text: str | None) -> int | list[int] | str | None:
    """``"64"`` -> ``64``; ``"48x64"`` -> ``[48, 64]`` (height, width); ``"native"`` kept.

    ``"native"`` (any case) keeps each image's own size; the datasets' ``image_size``
    argument takes it as it is.

    Args:
        text: the ``--image-size`` value as typed.

    Returns:
        The side, ``[height, width]``, ``"native"``, or ``None`` when no size was given.

    Raises:
        ConfigError: anything but SIDE, HxW with positive integers, or native.
    """
    if text is None:
        return None
    if text.strip().lower() == _NATIVE:
        return _NATIVE
    match = _SIZE.match(text)
    sizes = [int(group) for group in match.groups() if group is not None] if match else []
    if not sizes or any(size < 1 for size in sizes):
        raise ConfigError(
            f"Expected `--image-size` as SIDE or HxW (e.g. 64 or 48x64), or native, but got "
            f"{text!r}"
        )
    return sizes[0] if len(sizes) == 1 else sizes


def parse_eps(text: str) -> list[float]:
    """``"0,0.005,0.01"`` -> ``[0.0, 0.005, 0.01]`` (pixel space; 0 means clean).

    Args:
        text: comma-separated numbers as typed.

    Returns:
        The values in order.

    Raises:
        ConfigError: an entry that is not a number in [0, 1], or no entry at all.
    """
    values = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            value = float(part)
        except ValueError:
            raise ConfigError(
                f"Expected `--eps` as comma-separated numbers, but got {part!r}"
            ) from None
        if not math.isfinite(value) or not 0.0 <= value <= 1.0:
            raise ConfigError(
                f"Expected every `--eps` in [0, 1] (pixel space), but got {value}",
                hint="0.01 in pixel space is 2.55/255",
            )
        values.append(value)
    if not values:
        raise ConfigError("Expected at least one value in `--eps`, but got none")
    return values


def parse_attack_args(items: list[str] | None) -> dict[str, Any]:
    """Parse ``--attack-arg key=value`` options, refusing the arguments with their own option.

    ``--attack-arg eps=0.5`` beside ``--eps`` would leave two values for one argument, so
    eps, steps, seed and target are given only through ``--eps``, ``--steps``, ``--seed``
    and ``--target``, the same way in every command.

    Args:
        items: the option's values as typed, or ``None``.

    Returns:
        The further attack arguments.

    Raises:
        ConfigError: an item that is not key=value, or a key with its own option.
    """
    parsed = parse_assignments(items, option="--attack-arg")
    for key, option in _ATTACK_OPTIONS.items():
        if key in parsed:
            raise ConfigError(
                f"Expected `{key}` through `{option}`, but got `--attack-arg {key}=...`",
                hint=f"use {option} for {key}",
            )
    return parsed


def model_args(items: list[str] | None, num_classes: int) -> dict[str, Any]:
    """The arguments of a fresh model: ``--model-arg`` items, ``num_classes`` the dataset's.

    A ``num_classes`` of another value is refused before the model is built (the model
    could not be trained or attacked on the data, and a huge one would exhaust memory).

    Args:
        items: the ``--model-arg`` values as typed, or ``None``.
        num_classes: the dataset's number of classes.

    Returns:
        The arguments, with ``num_classes``.

    Raises:
        ConfigError: a bad item, or a ``num_classes`` that is not the dataset's.
    """
    kwargs = parse_assignments(items, option="--model-arg")
    given = kwargs.setdefault("num_classes", num_classes)
    if isinstance(given, bool) or given != num_classes:
        raise ConfigError(
            f"Expected `--model-arg num_classes` to be the dataset's number of classes "
            f"({num_classes}), but got {given!r}",
            hint="leave out num_classes: a fresh model gets the dataset's",
        )
    return kwargs


def dataset_overrides(
    items: list[str] | None, image_size: str | None, data_root: str | None
) -> dict[str, Any]:
    """The dataset arguments of ``--dataset-arg``, ``--image-size`` and ``--data-root``.

    Args:
        items: the ``--dataset-arg`` values as typed.
        image_size: the ``--image-size`` value as typed, or ``None``.
        data_root: the ``--data-root`` value, or ``None``.

    Returns:
        The arguments; ``--image-size`` and ``--data-root`` win over ``--dataset-arg``.

    Raises:
        ConfigError: a bad ``--dataset-arg`` item or ``--image-size``.
    """
    kwargs = parse_assignments(items, option="--dataset-arg")
    if image_size is not None:
        kwargs["image_size"] = parse_image_size(image_size)
    if data_root is not None:
        kwargs["root"] = data_root
    return kwargs


def check_count(value: int | None, option: str) -> None:
    """Refuse a count below 1 (``None`` passes: the option was not given).

    Raises:
        ConfigError: naming the option and the value.
    """
    if value is not None and value < 1:
        raise ConfigError(f"Expected `{option}` to be an int >= 1, but got {value}")
