"""The results of a bench run (``results.json``): what ``run_bench`` returns and the report reads.

``results.json`` is :meth:`BenchResults.to_dict` (schema ``robustseg.bench/3``): the
``schema``, the ``config`` and its hash, ``complete`` and the ``missing`` cell keys, the
``versions``, ``machine`` and ``seconds`` of the run, and its ``trainings``, ``cells``,
``threats``, ``sanity`` findings and ``diagnostics`` (every field: docs/bench.md, "Outputs").
The records are :mod:`robustseg.rundir.records`. ``threats`` lists the attack labels
(corruption names) of each family in config order. A config with a ``certify`` table adds
``certified``: one :class:`~robustseg.rundir.records.CertifiedCell` per training, sigma and
radius (a lower bound, apart from the attacked ``cells``); a file without the key (written
before it existed, or by a config without ``certify``) reads as having none. Only this
schema is read: a file of any
other schema is refused with one line saying how to recompute it (before 1.0, results are
not migrated; rerunning reuses the cache where its format matches).

Files are standard JSON: an undefined score (NaN, e.g. the IoU of a class absent from both
the labels and the predictions) is written as ``null`` and read back as NaN.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from robustseg.errors import ConfigError
from robustseg.rundir.labels import label_list
from robustseg.rundir.layout import RunDir
from robustseg.rundir.records import (
    CORRUPTION_WORST,
    MEAN_CORRUPTION,
    PATCH_WORST,
    WORST_CASE,
    CellResult,
    CertifiedCell,
    SanityFinding,
    TrainingRecord,
)

__all__ = ["SCHEMA", "BenchResults", "run_independent"]

#: The one schema of results.json this version writes and reads.
SCHEMA = "robustseg.bench/3"
#: The severities of a config that does not name them.
_DEFAULT_SEVERITIES = (1, 2, 3, 4, 5)
#: The fields of results.json that differ between two runs of the same grid.
_RUN_FIELDS = ("seconds", "machine", "computed_on")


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
            report shows a failed check as a warning.
        certified: the certified records (config key ``certify``), one per training, sigma
            and radius.
        machine: the machine that assembled these results.
        computed_on: the machines that computed the trainings and cells, in grid order of
            first appearance: ``{"machine": dict | None, "trainings": int, "cells": int}``
            each (``None``: records written before they named their machine). One entry
            equal to ``machine`` for a plain run; shards, workers, a resumed run or a cache
            from another host can give others.
    """

    config: dict[str, Any]
    config_hash: str
    cells: list[CellResult] = field(default_factory=list)
    trainings: list[TrainingRecord] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    versions: dict[str, Any] = field(default_factory=dict)
    machine: dict[str, Any] = field(default_factory=dict)
    computed_on: list[dict[str, Any]] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    sanity: list[SanityFinding] = field(default_factory=list)
    diagnostics: list[dict[str, Any]] = field(default_factory=list)
    threats: dict[str, list[str]] = field(default_factory=dict)
    certified: list[CertifiedCell] = field(default_factory=list)

    @property
    def certify(self) -> dict[str, Any] | None:
        """The config's ``certify`` table (normalised), or ``None``."""
        table = self.config.get("certify")
        return dict(table) if isinstance(table, dict) else None

    @property
    def certified_sigmas(self) -> list[float]:
        """The sigmas of the certified cells (none without ``certify``)."""
        return [float(s) for s in (self.certify or {}).get("sigma", [])]

    @property
    def radii(self) -> list[float]:
        """The certified radii, the certified family's columns (none without ``certify``)."""
        return [float(r) for r in (self.certify or {}).get("radii", [])]

    def certified_cell(
        self, model: str, defense: str, sigma: float, radius: float
    ) -> CertifiedCell | None:
        """The certified record of a training at ``sigma`` and ``radius``, or ``None``."""
        for c in self.certified:
            if (
                (c.model, c.defense) == (model, defense)
                and math.isclose(c.sigma, sigma, abs_tol=1e-12)
                and math.isclose(c.radius, radius, abs_tol=1e-12)
            ):
                return c
        return None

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
        """``(defense rows, eps columns, values)`` of one model and L-p attack; ``None`` =
        missing."""
        return self.family_matrix(model, "lp", attack, metric)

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
            "computed_on": [dict(entry) for entry in self.computed_on],
            "seconds": self.seconds,
            "trainings": [t.to_dict() for t in self.trainings],
            "cells": [c.to_dict() for c in self.cells],
            "sanity": [s.to_dict() for s in self.sanity],
            "diagnostics": [dict(d) for d in self.diagnostics],
            "threats": {k: list(v) for k, v in self.threats.items()},
            **({"certified": [c.to_dict() for c in self.certified]} if self._certifies else {}),
        }

    @property
    def _certifies(self) -> bool:
        return self.certify is not None or bool(self.certified)

    def content(self) -> dict[str, Any]:
        """:meth:`to_dict` without what changes from run to run of the same grid (the
        ``seconds``, the ``machine`` and ``computed_on``): what a rerun compares to know
        nothing changed."""
        return run_independent(self.to_dict())

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "the document") -> BenchResults:
        """Read back :meth:`to_dict`.

        Args:
            data: a results.json document.
            source: what ``data`` was read from, for the error message.

        Raises:
            ConfigError: the document is not a robustseg bench result of :data:`SCHEMA`.
        """
        if not isinstance(data, dict) or data.get("schema") != SCHEMA:
            found = data.get("schema") if isinstance(data, dict) else type(data).__name__
            raise ConfigError(
                f"{source} holds bench results of schema {found!r}, but this robustseg reads "
                f"only {SCHEMA!r}: rerun `robustseg bench --out DIR` to recompute them (the "
                "cache is reused where its format matches)"
            )
        try:
            return cls(
                config=data["config"],
                config_hash=data["config_hash"],
                cells=[CellResult.from_dict(c) for c in data["cells"]],
                trainings=[TrainingRecord(**t) for t in data["trainings"]],
                missing=list(data["missing"]),
                versions=data["versions"],
                machine=data["machine"],
                computed_on=[dict(entry) for entry in data.get("computed_on", [])],
                seconds=data["seconds"],
                sanity=[SanityFinding(**s) for s in data["sanity"]],
                diagnostics=[dict(d) for d in data["diagnostics"]],
                threats={str(k): [str(v) for v in vs] for k, vs in data["threats"].items()},
                certified=[CertifiedCell.from_dict(c) for c in data.get("certified", [])],
            )
        except (KeyError, TypeError, AttributeError) as exc:
            raise ConfigError(f"{source} is not a valid bench result: {exc!r}") from None

    @classmethod
    def load(cls, path: str | Path) -> BenchResults:
        """Load ``results.json`` (or the directory holding it).

        Raises:
            ConfigError: missing or unreadable file, or a file of another schema, naming it.
        """
        file = Path(path)
        if file.is_dir():
            file = RunDir(file).results_json
        try:
            data = json.loads(file.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(
                f"No bench results at {file}", hint="run `robustseg bench --out DIR` first"
            ) from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ConfigError(f"Cannot read bench results {file}: {exc}") from None
        return cls.from_dict(data, source=str(file))


def run_independent(document: dict[str, Any]) -> dict[str, Any]:
    """A results.json document without the fields that differ between two runs of the same
    grid (``seconds``, ``machine``, ``computed_on``)."""
    return {k: v for k, v in document.items() if k not in _RUN_FIELDS}


def _metric(cell: CellResult, metric: str) -> float | None:
    value = getattr(cell, metric, None)
    return None if value is None else float(value)
