"""Reading a bench config from a TOML file, with CLI flags applied on top (the keys are
:class:`~robustseg.bench.config.BenchConfig`'s; see docs/bench.md)."""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from robustseg.bench.config import BenchConfig, from_mapping
from robustseg.errors import ConfigError

__all__ = ["load_config"]

#: Keys whose TOML value is an array (the CLI's comma-separated text is for flags only).
_ARRAY_KEYS = ("eps", "patch_areas", "severities")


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

    Args:
        path: the TOML file.
        overrides: keys set on top of the file's (``None`` values leave the file's).

    Returns:
        The config.

    Raises:
        ConfigError: the file is missing, is not valid TOML, or holds invalid keys/values
            (the message starts with the file's name).
    """
    file = Path(path)
    data = _read_toml(file)
    for key in _ARRAY_KEYS:
        if isinstance(data.get(key), str):
            raise ConfigError(
                f"{file}: Expected `{key}` to be a TOML array of numbers, but got the text "
                f"{data[key]!r}",
                hint=f"write {key} = [{data[key]}] (brackets, no quotes)",
            )
    try:
        config = from_mapping(data)
        return from_mapping(dict(overrides or {}), base=config) if overrides else config
    except ConfigError as exc:
        raise ConfigError(f"{file}: {exc.message}", hint=exc.hint) from None
