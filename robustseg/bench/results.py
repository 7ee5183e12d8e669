"""The results of a bench run: one record per (model, defense, attack, eps) cell.

``results.json`` is :meth:`BenchResults.to_dict` (schema ``robustseg.bench/3``)::

    {
      "schema": "robustseg.bench/3",
      "config": {...},            # BenchConfig.to_dict()
      "config_hash": "...",
      "complete": true,           # false while cells are missing (partial run)
      "missing": ["segformer/at/pgd/0.05", ...],
      "versions": {"robustseg": "0.1.0", "torch": "...", ...},
      "machine": {...},
      "seconds": {"total": ..., "train": ..., "eval": ...},
      "trainings": [{"model", "defense", "train_hash", "seconds", "epochs", "best_val_miou",
                     "checkpoint"}],
      "cells": [{"model", "defense", "attack", "eps", "kind", "miou", "per_class_iou",
                 "pixel_accuracy", "obstacle_as_free", "free_as_obstacle", "num_images",
                 "seconds", "train_hash", "cell_hash", "seed", "mean_class_accuracy",
                 "mean_image_miou", "dataset_level_miou", "worst_of", "family", "column"}],
      "threats": {"lp": [...], "universal": [...], "patch": [...], "corruption": [...]},
      "sanity": [{"level", "check", "message"}],
      "diagnostics": [{"model", "defense", "check", "eps", "value", "reference", "passed",
                       "message"}]
    }

Every cell belongs to a threat family (:mod:`robustseg.bench.families`), ``family`` with
its ``column``: ``lp`` and ``universal`` cells at an eps (``column`` = ``eps``; the clean
cell is repeated as eps 0 of every L-p and universal row), ``patch`` cells at an area
(``column`` = the area, ``eps`` = the patch's own, 1), ``corruption`` cells at a severity
(``column`` = the severity, ``eps`` = 0). ``threats`` lists the attack labels (corruption
names) of each family in config order. A family's summary rows: ``worst-case`` (the L-p
attacks only, as before), ``worst-case:patch`` (per area, per image the worst of the patch
attacks), ``worst-case:corruption`` (per severity, per image the worst corruption) and
``mean-corruption`` (per severity the mean over the corruptions of each score, ``kind``
``mean``; ``column`` 0 is the mean over every severity). A ``robustseg.bench/2`` file
(written before families existed) still loads: its cells are family ``lp`` with
``column`` = ``eps`` and its ``threats`` are every attack as ``lp``.

A ``robustseg.bench/1`` file (written before ``mean_class_accuracy``, ``mean_image_miou``,
``dataset_level_miou``, ``worst_of`` and ``diagnostics`` existed) still loads: its cells get
NaN for the two scores, ``None`` for the other two, and the results no diagnostics.

Files are standard JSON: an undefined score (NaN, e.g. the IoU of a class absent from both
the labels and the predictions) is written as ``null`` and read back as NaN.

``kind`` is ``clean`` (eps 0: no attack; repeated under every attack so each attack's row is
whole), ``attack``, or ``worst-case`` (attack ``"worst-case"``: per image, the prediction under
whichever listed attack hurt that image most; its ``worst_of`` names those attacks).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from robustseg.errors import ConfigError

__all__ = [
    "CORRUPTION_WORST",
    "DIAGNOSTIC_CHECKS",
    "MEAN_CORRUPTION",
    "PATCH_WORST",
    "SCHEMA",
    "WORST_CASE",
    "BenchResults",
    "CellResult",
    "SanityFinding",
    "TrainingRecord",
    "cell_key",
]

SCHEMA = "robustseg.bench/3"
#: Every schema :meth:`BenchResults.from_dict` reads (older ones get defaults).
_READABLE_SCHEMAS = ("robustseg.bench/1", "robustseg.bench/2", SCHEMA)
WORST_CASE = "worst-case"
#: Per area, per image the worst of the patch attacks.
PATCH_WORST = "worst-case:patch"
#: Per severity, per image the worst corruption.
CORRUPTION_WORST = "worst-case:corruption"
#: Per severity (and over all at column 0), the mean of each score over the corruptions.
MEAN_CORRUPTION = "mean-corruption"
#: The severities of a config that does not name them.
_DEFAULT_SEVERITIES = (1, 2, 3, 4, 5)
#: The gradient-masking checks a record of ``BenchResults.diagnostics`` can name.
DIAGNOSTIC_CHECKS = ("more-iterations", "large-eps", "transfer", "gradient-free")


class _Record:
    """A record of results.json: a dataclass written as a dict of its fields."""

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict."""
        return asdict(self)  # type: ignore[call-overload]


@dataclass
class CellResult(_Record):
    """The scores of one trained (model, defense) under one attack at one eps.

    Attributes:
        miou: dataset-level mean IoU (one confusion matrix over the test set).
        pixel_accuracy: correctly classified valid pixels / valid pixels (aAcc).
        mean_class_accuracy: mean over the classes present in the labels of the class's
            recall (mAcc); NaN in a file written before it existed.
        mean_image_miou: mean over images of each image's own mIoU (NaN-aware); NaN in a
            file written before it existed.
        dataset_level_miou: for an attack with several runs (``sea``), the dataset-level
            worst case: per image the run chosen greedily to lower the dataset mIoU most;
            ``None`` for other attacks.
        worst_of: for a ``worst-case`` row, the labels of the attacks it is the worst case
            of; ``None`` for other rows.
        family: the threat family (``lp``, ``universal``, ``patch``, ``corruption``);
            ``lp`` in a file written before families existed.
        column: the cell's column: eps (``lp``, ``universal``), area (``patch``) or
            severity (``corruption``); ``eps`` in a file written before families existed.
    """

    model: str
    defense: str
    attack: str
    eps: float
    kind: str
    miou: float
    per_class_iou: dict[str, float]
    pixel_accuracy: float
    obstacle_as_free: float | None
    free_as_obstacle: float | None
    num_images: int
    seconds: float
    train_hash: str
    cell_hash: str
    seed: int
    mean_class_accuracy: float = math.nan
    mean_image_miou: float = math.nan
    dataset_level_miou: float | None = None
    worst_of: list[str] | None = None
    family: str = "lp"
    column: float | None = None

    def __post_init__(self) -> None:
        if self.column is None:
            self.column = self.eps

    @property
    def key(self) -> str:
        """``model/defense/attack/eps``; ``.../attack/area=0.05`` for a patch cell,
        ``.../name/severity=3`` for a corruption cell."""
        return cell_key(self.model, self.defense, self.attack, self.family, self.column)


@dataclass
class TrainingRecord(_Record):
    """One trained (model, defense)."""

    model: str
    defense: str
    train_hash: str
    seconds: float
    epochs: int
    best_val_miou: float | None
    checkpoint: str


@dataclass
class SanityFinding(_Record):
    """A check on the results: ``level`` is ``ok``, ``warning`` or ``info``."""

    level: str
    check: str
    message: str

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict."""
        return asdict(self)


@dataclass
class BenchResults:
    """Everything a bench run produced; what ``run_bench`` returns and results.json holds.

    Attributes:
        sanity: the findings of the sanity checks (a failed gradient-masking diagnostic is
            also here, as ``SanityFinding("warning", "gradient-masking", message)``).
        diagnostics: the gradient-masking diagnostics, one dict per check and (model,
            defense): ``{"model": str, "defense": str, "check": "more-iterations" |
            "large-eps" | "transfer" | "gradient-free", "eps": float, "value": float,
            "reference": float, "passed": bool, "message": str}``, where ``value`` and
            ``reference`` are the two mIoUs the check compares and ``message`` is one
            sentence a user understands. The bench runner fills it (``--strong``); the
            report shows a failed check as a warning. Empty in a file written before it
            existed.
    """

    config: dict[str, Any]
    config_hash: str
    cells: list[CellResult] = field(default_factory=list)
    trainings: list[TrainingRecord] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    versions: dict[str, Any] = field(default_factory=dict)
    machine: dict[str, Any] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    sanity: list[SanityFinding] = field(default_factory=list)
    diagnostics: list[dict[str, Any]] = field(default_factory=list)
    threats: dict[str, list[str]] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        """Whether every cell of the grid is present."""
        return not self.missing

    @property
    def models(self) -> list[str]:
        """Model labels in config order."""
        return [m["label"] for m in self.config["models"]]

    @property
    def defenses(self) -> list[str]:
        """Defense labels in config order."""
        return [d["label"] for d in self.config["defenses"]]

    @property
    def attacks(self) -> list[str]:
        """The L-p attack labels in config order, plus ``worst-case`` when there are several."""
        names = self.threats.get("lp", []) if self.threats else label_list(self.config["attacks"])
        return [*names, WORST_CASE] if len(names) > 1 else list(names)

    def family_attacks(self, family: str) -> list[str]:
        """The rows of a family: its attacks (corruptions), then its summary rows
        (``worst-case:patch`` with several patch attacks; ``worst-case:corruption`` with
        several corruptions, and ``mean-corruption``)."""
        if family == "lp":
            return self.attacks
        names = list(self.threats.get(family, []))
        if family == "patch" and len(names) > 1:
            names.append(PATCH_WORST)
        if family == "corruption" and names:
            names += [CORRUPTION_WORST, MEAN_CORRUPTION] if len(names) > 1 else [MEAN_CORRUPTION]
        return names

    @property
    def families(self) -> list[str]:
        """The threat families with at least one attack, in report order."""
        order = ("lp", "universal", "patch", "corruption")
        return [f for f in order if self.family_attacks(f)]

    def columns(self, family: str) -> list[float]:
        """A family's columns: eps for ``lp`` and ``universal`` (0: clean), the areas of
        ``patch``, the severities of ``corruption``."""
        if family == "patch":
            return [float(a) for a in self.config.get("patch_areas", [])]
        if family == "corruption":
            return [float(s) for s in self.config.get("severities", _DEFAULT_SEVERITIES)]
        return self.eps

    def family_cell(
        self, model: str, defense: str, attack: str, family: str, column: float
    ) -> CellResult | None:
        """The cell of ``attack`` of ``family`` at ``column``, or ``None`` when missing."""
        for c in self.cells:
            if (
                (c.model, c.defense, c.attack, c.family) == (model, defense, attack, family)
                and c.column is not None
                and math.isclose(c.column, column, abs_tol=1e-12)
            ):
                return c
        return None

    def clean_cell(self, model: str, defense: str) -> CellResult | None:
        """The clean cell of a training (under whichever row it is repeated), or ``None``."""
        return next(
            (c for c in self.cells if (c.model, c.defense, c.kind) == (model, defense, "clean")),
            None,
        )

    def family_matrix(
        self, model: str, family: str, attack: str, metric: str = "miou"
    ) -> tuple[list[str], list[float], list[list[float | None]]]:
        """``(defense rows, columns, values)`` of one model and row of a family."""
        values = [
            [
                None
                if (c := self.family_cell(model, d, attack, family, col)) is None
                else _metric(c, metric)
                for col in self.columns(family)
            ]
            for d in self.defenses
        ]
        return self.defenses, self.columns(family), values

    @property
    def eps(self) -> list[float]:
        """The eps columns."""
        return [float(e) for e in self.config["eps"]]

    def cell(self, model: str, defense: str, attack: str, eps: float) -> CellResult | None:
        """The L-p cell (the clean one at eps 0), or ``None`` when it is missing."""
        return self.family_cell(model, defense, attack, "lp", eps)

    def matrix(
        self, model: str, attack: str, metric: str = "miou"
    ) -> tuple[list[str], list[float], list[list[float | None]]]:
        """``(defense rows, eps columns, values)`` of one model and attack; ``None`` = missing."""
        rows = self.defenses
        values: list[list[float | None]] = []
        for defense in rows:
            row: list[float | None] = []
            for eps in self.eps:
                c = self.cell(model, defense, attack, eps)
                row.append(None if c is None else _metric(c, metric))
            values.append(row)
        return rows, self.eps, values

    def to_dict(self) -> dict[str, Any]:
        """The results.json document."""
        return {
            "schema": SCHEMA,
            "config": self.config,
            "config_hash": self.config_hash,
            "complete": self.complete,
            "missing": self.missing,
            "versions": self.versions,
            "machine": self.machine,
            "seconds": self.seconds,
            "trainings": [t.to_dict() for t in self.trainings],
            "cells": [c.to_dict() for c in self.cells],
            "sanity": [s.to_dict() for s in self.sanity],
            "diagnostics": [dict(d) for d in self.diagnostics],
            "threats": {k: list(v) for k, v in self.threats.items()},
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BenchResults:
        """Read back :meth:`to_dict`.

        Raises:
            ConfigError: the document is not a robustseg bench result.
        """
        if not isinstance(data, dict) or data.get("schema") not in _READABLE_SCHEMAS:
            found = data.get("schema") if isinstance(data, dict) else type(data).__name__
            raise ConfigError(
                "Expected a robustseg bench result (schema "
                f"{', '.join(_READABLE_SCHEMAS[:-1])} or {_READABLE_SCHEMAS[-1]}), "
                f"but got {found!r}"
            )
        return cls(
            config=data["config"],
            config_hash=data["config_hash"],
            cells=[_cell_from_dict(c) for c in data.get("cells", [])],
            trainings=[TrainingRecord(**t) for t in data.get("trainings", [])],
            missing=list(data.get("missing", [])),
            versions=data.get("versions", {}),
            machine=data.get("machine", {}),
            seconds=data.get("seconds", {}),
            sanity=[SanityFinding(**s) for s in data.get("sanity", [])],
            diagnostics=[dict(d) for d in data.get("diagnostics", [])],
            threats=_threats(data),
        )

    @classmethod
    def load(cls, path: str | Path) -> BenchResults:
        """Load ``results.json`` (or the directory holding it).

        Raises:
            ConfigError: missing or unreadable file, naming it.
        """
        file = Path(path)
        if file.is_dir():
            file = file / "results.json"
        try:
            data = json.loads(file.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(
                f"No bench results at {file}", hint="run `robustseg bench --out DIR` first"
            ) from None
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"Cannot read bench results {file}: {exc}") from None
        try:
            return cls.from_dict(data)
        except (KeyError, TypeError) as exc:
            raise ConfigError(f"{file} is not a valid bench result: {exc}") from None


def _threats(data: dict[str, Any]) -> dict[str, list[str]]:
    """The ``threats`` of a results document; before schema 3, every attack is ``lp``."""
    threats = data.get("threats")
    if isinstance(threats, dict):
        return {str(k): [str(v) for v in vs] for k, vs in threats.items()}
    return {"lp": label_list(data["config"].get("attacks", []))}


def cell_key(model: str, defense: str, attack: str, family: str, column: float | None) -> str:
    """The key of a cell in ``missing`` and reports: ``model/defense/attack/eps``, with
    ``area=`` / ``severity=`` before the column of a patch / corruption cell."""
    prefix = {"patch": "area=", "corruption": "severity="}.get(family, "")
    return f"{model}/{defense}/{attack}/{prefix}{(column or 0.0):g}"


def _undefined_as_nan(value: Any) -> float:
    return math.nan if value is None else float(value)


def _cell_from_dict(data: dict[str, Any]) -> CellResult:
    """A cell read back: JSON ``null`` (how NaN is written) is NaN again for the scores that
    always exist; ``obstacle_as_free`` / ``free_as_obstacle`` stay ``None`` (undefined or
    not applicable)."""
    cell = dict(data)
    for name in ("miou", "pixel_accuracy", "mean_class_accuracy", "mean_image_miou"):
        cell[name] = _undefined_as_nan(cell.get(name))
    cell["per_class_iou"] = {k: _undefined_as_nan(v) for k, v in cell["per_class_iou"].items()}
    return CellResult(**cell)


def _metric(cell: CellResult, metric: str) -> float | None:
    value = getattr(cell, metric, None)
    return None if value is None else float(value)


def format_value(value: float | None, digits: int = 3) -> str:
    """A score for tables: ``0.812``, ``-`` for missing, ``nan`` for undefined."""
    if value is None:
        return "-"
    if math.isnan(value):
        return "nan"
    return f"{value:.{digits}f}"


def eps_label(eps: float) -> str:
    """Column header of an eps (``clean`` for 0)."""
    return "clean" if eps == 0 else f"{eps:g}"


def label_list(items: Sequence[dict[str, Any]]) -> list[str]:
    """Labels of component dicts."""
    return [i["label"] for i in items]
