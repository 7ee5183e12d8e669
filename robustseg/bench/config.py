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
docs/bench.md for every key. The components of the grid are
:mod:`robustseg.bench.components`, the checks of each value
:mod:`robustseg.bench._config_values`; a TOML file is read by
:mod:`robustseg.bench.config_file`, the ``--quick`` preset is :mod:`robustseg.bench.quick`.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import field
from pathlib import Path
from typing import Annotated, Any

from pydantic import ConfigDict
from pydantic import dataclasses as pydantic_dataclasses

from robustseg.bench._config_values import (
    parse_components,
    parse_corruptions,
    parse_eps,
    parse_image_size,
    parse_max_memory,
    parse_out,
    parse_patch_areas,
    parse_severities,
    parse_table,
    parse_train,
    parse_val_fraction,
)
from robustseg.bench.certify_settings import parse_certify
from robustseg.bench.components import ComponentSpec
from robustseg.bench.export_settings import parse_export
from robustseg.validation import (
    check_int,
    check_seed,
    check_str,
    config_errors,
    field_check,
    parse_bool,
)

__all__ = ["DEFAULT_EPS", "DEFAULT_VAL_SPLIT", "BenchConfig", "from_mapping"]

DEFAULT_EPS = (0.0, 0.005, 0.01, 0.02, 0.05)
#: The validation split a config names unless it says otherwise; only this default falls back
#: to a held-out share of the training split when the dataset has no such split.
DEFAULT_VAL_SPLIT = "val"

_Components = Annotated[tuple[ComponentSpec, ...], field_check(parse_components)]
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
        certify: the ``certified`` family's settings (``sigma``, a float or a list, ``n0``,
            ``n``, ``alpha``, ``radii``, ``correction``): one cell per training and sigma,
            certified by ``segcertify`` at every radius (see
            :mod:`robustseg.bench.certify_settings`); ``None`` (default): no such family.
        export: write each training's best checkpoint as an ONNX file (and an INT8 copy)
            under ``OUT/exports`` (``true`` or a table, see
            :mod:`robustseg.bench.export_settings`); ``None`` (default): none. It changes no
            score, so it is no part of the config hash or of any cache key.

    Raises:
        ConfigError: an unknown key or a bad value, naming the key.
    """

    out: Annotated[Path, field_check(parse_out)] = Path("robustseg-runs/default")
    dataset: _Name = "synthetic-indoor"
    dataset_args: Annotated[Mapping[str, Any], field_check(parse_table)] = field(
        default_factory=dict
    )
    data_root: Annotated[str | None, field_check(check_str, optional=True)] = None
    image_size: Annotated[int | tuple[int, int] | str, field_check(parse_image_size)] = 64
    train_split: _Name = "train"
    val_split: Annotated[str, field_check(check_str, empty=True)] = DEFAULT_VAL_SPLIT
    val_fraction: Annotated[float, field_check(parse_val_fraction)] = 0.1
    test_split: _Name = "test"
    max_train_items: _Limit = 0
    max_test_items: _Limit = 0
    # SegFormer-B0 (3.7 M parameters) at 64 px: CPU-sized, and big enough to be as vulnerable
    # as the paper's models (the 0.1 M-parameter "tiny" variant barely reacts to eps 0.01).
    models: _Components = (ComponentSpec("segformer", {"variant": "b0"}),)
    defenses: _Components = tuple(ComponentSpec(n) for n in ("none", "at", "mixed-at", "hidden-at"))
    attacks: _Components = (ComponentSpec("pgd", {"steps": 10}),)
    eps: Annotated[tuple[float, ...], field_check(parse_eps)] = DEFAULT_EPS
    epochs: _Count = 5
    train: Annotated[Mapping[str, Any], field_check(parse_train)] = field(default_factory=dict)
    eval_batch_size: _Count = 32
    max_memory: Annotated[int | str | None, field_check(parse_max_memory)] = None
    device: _Name = "auto"
    seed: Annotated[int, field_check(check_seed, minimum=0)] = 0
    strong: Annotated[bool, field_check(parse_bool)] = False
    strong_steps: Annotated[int | None, field_check(check_int, optional=True, minimum=1)] = None
    diagnostics: Annotated[bool | None, field_check(parse_bool, optional=True)] = None
    patch_areas: Annotated[tuple[float, ...], field_check(parse_patch_areas)] = ()
    corruptions: Annotated[tuple[str, ...], field_check(parse_corruptions)] = ()
    severities: Annotated[tuple[int, ...], field_check(parse_severities)] = (1, 2, 3, 4, 5)
    certify: Annotated[Mapping[str, Any] | None, field_check(parse_certify, optional=True)] = None
    export: Annotated[Mapping[str, Any] | None, field_check(parse_export, optional=True)] = None

    @property
    def runs_diagnostics(self) -> bool:
        """Whether the gradient-masking diagnostics run: ``diagnostics``, else ``strong``."""
        return self.strong if self.diagnostics is None else self.diagnostics

    def with_overrides(self, **overrides: Any) -> BenchConfig:
        """A copy with some keys replaced (values parsed as in a TOML file)."""
        return from_mapping(overrides, base=self)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable form of every field, which :func:`from_mapping` reads back."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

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

    Args:
        data: config keys and their values (as in a TOML file).
        base: the config the keys are set on (default: the default config).

    Returns:
        The config.

    Raises:
        ConfigError: unknown keys (with the closest known key), wrong types or values.
    """
    values = {k: v for k, v in data.items() if v is not None or k == "data_root"}
    return dataclasses.replace(base or BenchConfig(), **values)
