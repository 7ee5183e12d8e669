"""Bench results assembled from the cache: every cell of the grid that is there, in order.

Every score of a cell comes from its cached per-image confusion matrices ``[N, C, C]``:
the dataset-level mIoU, per-class IoU, aAcc and mAcc from their sum, the mean per-image mIoU
from the matrices themselves. A cell record carrying ``"dataset_level": {"miou", "runs",
"chosen"}`` (an attack of several runs, such as ``sea``) gives ``dataset_level_miou``.
Each family's summary rows (``worst-case``, ``worst-case:patch``, ``worst-case:corruption``,
``mean-corruption``) are computed here from the cached cells (see
:mod:`robustseg.rundir.results`). ``machine`` is this process's; ``computed_on`` counts the
machines the trainings' and cells' records name (the processes that computed them).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from dataclasses import fields
from typing import Any

import numpy as np
import torch

from robustseg._provenance import library_versions, machine_info, stable_hash
from robustseg.bench.components import ComponentSpec
from robustseg.bench.families import CERTIFIED, CLEAN, FAMILIES, PlannedCell, attacks_of
from robustseg.bench.grid import PreparedGrid
from robustseg.bench.sanity import run_sanity_checks
from robustseg.bench.train_and_evaluate import Cell
from robustseg.datasets.base import SegDataset
from robustseg.metrics import mean_image_miou, per_image_miou, scores_from_confusion
from robustseg.rundir.records import (
    CORRUPTION_WORST,
    MEAN_CORRUPTION,
    PATCH_WORST,
    WORST_CASE,
    CellResult,
    TrainingRecord,
    cell_key,
    certified_key,
)
from robustseg.rundir.results import BenchResults
from robustseg.rundir.store import BenchStore

__all__ = ["assemble", "computed_on"]


def assemble(
    prep: PreparedGrid,
    store: BenchStore,
    *,
    seconds: dict[str, float],
    started: float,
) -> BenchResults:
    """The :class:`BenchResults` of everything cached for the grid.

    Cells that are not cached are listed in ``missing``; the sanity checks run on the rest.

    Args:
        prep: the prepared grid.
        store: the cache.
        seconds: the time spent training and evaluating in this run.
        started: ``time.perf_counter()`` when the run started.
    """
    config = prep.config
    results = BenchResults(
        config=config.to_dict(),
        config_hash=prep.config_hash,
        versions=library_versions(),
        machine=machine_info(),
        threats=_threats(prep),
    )
    computed: list[tuple[str, Any]] = []  # ("trainings" | "cells", the record's machine)
    for model_spec, defense_spec in prep.trainings():
        train_hash = prep.keys.train_hash(model_spec, defense_spec)
        record = store.training_record(train_hash)
        if record is None:
            continue
        names = {f.name for f in fields(TrainingRecord)}
        results.trainings.append(TrainingRecord(**{k: record[k] for k in names if k in record}))
        computed.append(("trainings", record.get("machine")))
        cells: dict[tuple[str, str, float], Cell] = {}
        labels = (model_spec, defense_spec, train_hash)
        for cell in prep.cell_plan():
            cell_hash = prep.cell_hash(train_hash, cell)
            cached = store.cell(cell_hash)
            if cached is None:
                continue
            computed.append(("cells", cached[0].get("machine")))
            if cell.family == CERTIFIED:  # its own records, one per radius
                from robustseg.bench.certified_cells import certified_records

                results.certified += certified_records(prep, cell, cached, (*labels, cell_hash))
                continue
            cells[(cell.family, cell.label, cell.column)] = cached
            results.cells += _cell_results(prep, results, cell, cached, (*labels, cell_hash))
        results.cells += _summaries(prep, cells, labels)
    results.cells += _mean_corruption(results, config.severities)
    results.missing = _missing(results)
    results.computed_on = computed_on(computed)
    results.seconds = {"total": time.perf_counter() - started, **seconds}
    results.sanity = run_sanity_checks(results)
    return results


def computed_on(units: Iterable[tuple[str, Any]]) -> list[dict[str, Any]]:
    """``[{"machine": ..., "trainings": n, "cells": m}]``: how many of ``units`` (``(kind,
    machine)``, kind ``"trainings"`` or ``"cells"``) each distinct machine computed, in order
    of first appearance; a machine that is not a dict (not recorded) counts as ``None``."""
    entries: dict[str, dict[str, Any]] = {}
    for kind, machine in units:
        machine = machine if isinstance(machine, dict) else None
        key = json.dumps(machine, sort_keys=True, default=str)
        entry = entries.setdefault(key, {"machine": machine, "trainings": 0, "cells": 0})
        entry[kind] += 1
    return list(entries.values())


def _threats(prep: PreparedGrid) -> dict[str, list[str]]:
    """The labels of each family's attacks (corruption names), families without any left out."""
    threats = {f: [a.display for a in attacks_of(prep.config, f)] for f in FAMILIES[:3]}
    threats["corruption"] = list(prep.config.corruptions)
    return {f: names for f, names in threats.items() if names}


def _missing(results: BenchResults) -> list[str]:
    """The keys of every cell of every family (summary rows included) not in ``results``,
    then those of the certified cells (``model/defense/certified/sigma=S``) not there."""
    present = {c.key for c in results.cells}
    certified = {certified_key(c.model, c.defense, c.sigma) for c in results.certified}
    return [
        key
        for family in results.families
        for m in results.models
        for d in results.defenses
        for a in results.family_attacks(family)
        for column in results.columns(family)
        if (key := cell_key(m, d, a, family, column)) not in present
    ] + [
        key
        for m in results.models
        for d in results.defenses
        for sigma in results.certified_sigmas
        if (key := certified_key(m, d, sigma)) not in certified
    ]


def _scores(matrices: np.ndarray, test_set: SegDataset) -> dict[str, Any]:
    """The scores of a cell from its per-image confusion matrices ``[N, C, C]``."""
    per_image = torch.from_numpy(matrices)
    scores = scores_from_confusion(per_image.sum(dim=0), test_set.class_names, test_set.free_class)
    return {
        "miou": scores.miou,
        "per_class_iou": scores.per_class_iou,
        "pixel_accuracy": scores.pixel_accuracy,
        "obstacle_as_free": scores.obstacle_as_free,
        "free_as_obstacle": scores.free_as_obstacle,
        "mean_class_accuracy": scores.mean_class_accuracy,
        "mean_image_miou": mean_image_miou(per_image),
    }


def _dataset_level_miou(record: dict[str, Any]) -> float | None:
    """The dataset-level worst case a cell of several runs recorded (``None`` otherwise)."""
    level = record.get("dataset_level")
    miou = level.get("miou") if isinstance(level, dict) else None
    return None if miou is None else float(miou)


def _rows_of(results: BenchResults, cell: PlannedCell) -> list[tuple[str, str]]:
    """``(row, family)`` of each record of a cell: the clean cell is the eps-0 column of
    every L-p and universal row (of a row named ``clean`` when there is none)."""
    if cell.family != CLEAN:
        return [(cell.label, cell.family)]
    rows = [(a, "lp") for a in results.threats.get("lp", [])]
    rows += [(a, "universal") for a in results.threats.get("universal", [])]
    return rows or [(CLEAN, "lp")]


#: A runtime-scored cell's record fields (``score_with``), copied into its results.
_RUNTIME_FIELDS = ("scored_with", "torch_scores", "runtime_minus_torch")


def _cell_results(
    prep: PreparedGrid,
    results: BenchResults,
    cell: PlannedCell,
    cached: Cell,
    labels: tuple[ComponentSpec, ComponentSpec, str, str],
) -> list[CellResult]:
    """One record per row the cell is part of."""
    record, matrices = cached
    model, defense, train_hash, cell_hash = labels
    scores = _scores(matrices, prep.test_split)
    return [
        CellResult(
            model=model.display,
            defense=defense.display,
            attack=name,
            eps=cell.eps,
            kind="clean" if cell.family == CLEAN else "attack",
            num_images=record["num_images"],
            seconds=record["seconds"] + record.get("fit_seconds", 0.0),
            train_hash=train_hash,
            cell_hash=cell_hash,
            seed=prep.config.seed,
            dataset_level_miou=_dataset_level_miou(record),
            family=family,
            column=cell.column,
            **{k: record[k] for k in _RUNTIME_FIELDS if k in record},
            **scores,
        )
        for name, family in _rows_of(results, cell)
    ]


def _summaries(
    prep: PreparedGrid,
    cells: dict[tuple[str, str, float], Cell],
    labels: tuple[ComponentSpec, ComponentSpec, str],
) -> list[CellResult]:
    """The per-image worst cases of a training: ``worst-case`` over the L-p attacks at each
    eps (the clean cell at eps 0), ``worst-case:patch`` over the patch attacks at each area,
    ``worst-case:corruption`` over the corruptions at each severity; each where the family
    has at least two attacks and every cell is cached."""
    config = prep.config
    groups: list[tuple[str, str, list[str], list[float]]] = [
        ("lp", WORST_CASE, [a.display for a in attacks_of(config, "lp")], list(config.eps)),
        (
            "patch",
            PATCH_WORST,
            [a.display for a in attacks_of(config, "patch")],
            list(config.patch_areas),
        ),
        (
            "corruption",
            CORRUPTION_WORST,
            list(config.corruptions),
            [float(s) for s in config.severities],
        ),
    ]
    out = []
    for family, name, worst_of, columns in groups:
        if len(worst_of) < 2:
            continue
        for column in columns:
            keys = [(family, a, column) for a in worst_of]
            if family == "lp" and column == 0:
                keys = [(CLEAN, CLEAN, 0.0)]
            if all(key in cells for key in keys):
                chosen = _worst([cells[key][1] for key in keys])
                cell = _summary_cell(prep, labels, (family, name, column), chosen, worst_of)
                cell.scored_with = _scored_with([cells[key][0] for key in keys])
                out.append(cell)
    return out


def _scored_with(records: list[dict[str, Any]]) -> str | None:
    """The runtime every member of a worst case was scored with (its matrices are that
    runtime's), or ``None`` where any member was scored with torch."""
    names = {record.get("scored_with") for record in records}
    return names.pop() if len(names) == 1 else None


def _worst(matrices: list[np.ndarray]) -> np.ndarray:
    """Per image, the matrices of whichever cell has the lowest per-image mIoU."""
    per_attack = np.stack(matrices)  # [A, N, C, C]
    scores = per_image_miou(torch.from_numpy(per_attack)).numpy()  # [A, N]
    worst = np.nan_to_num(scores, nan=np.inf).argmin(axis=0)
    return per_attack[worst, np.arange(per_attack.shape[1])]


def _summary_cell(
    prep: PreparedGrid,
    labels: tuple[ComponentSpec, ComponentSpec, str],
    row: tuple[str, str, float],
    chosen: np.ndarray,
    worst_of: list[str],
) -> CellResult:
    """A worst-case record (``worst-case`` keeps the hash it had before families)."""
    model, defense, train_hash = labels
    family, name, column = row
    clean = family == "lp" and column == 0
    eps = {"patch": 1.0, "corruption": 0.0}.get(family, column)
    return CellResult(
        model=model.display,
        defense=defense.display,
        attack=name,
        eps=eps,
        kind="clean" if clean else WORST_CASE,
        num_images=int(chosen.shape[0]),
        seconds=0.0,
        train_hash=train_hash,
        cell_hash=stable_hash(
            [train_hash, name, column] if family == "lp" else [train_hash, name, family, column]
        ),
        seed=prep.config.seed,
        worst_of=list(worst_of),
        family=family,
        column=column,
        **_scores(chosen, prep.test_split),
    )


def _mean(values: list[float | None]) -> float | None:
    if any(v is None for v in values):
        return None
    return float(np.mean(np.asarray(values, dtype=np.float64)))


def _mean_corruption(results: BenchResults, severities: tuple[int, ...]) -> list[CellResult]:
    """Per training and severity, the mean of each score over the corruptions (column 0:
    over every severity), where every corruption cell it averages is there."""
    names = results.threats.get("corruption", [])
    out = []
    for model in results.models if names else []:
        for defense in results.defenses:
            by_column = {
                float(s): [results.family_cell(model, defense, n, "corruption", s) for n in names]
                for s in severities
            }
            by_column[0.0] = [c for group in by_column.values() for c in group]
            for column, group in by_column.items():
                present = [c for c in group if c is not None]
                if present and len(present) == len(group):
                    out.append(_averaged(present, column))
    return out


def _averaged(cells: list[CellResult], column: float) -> CellResult:
    """The ``mean-corruption`` record of ``cells``: each score their mean."""
    first = cells[0]
    classes = list(first.per_class_iou)
    scores = {
        name: _mean([getattr(c, name) for c in cells])
        for name in ("miou", "pixel_accuracy", "obstacle_as_free", "free_as_obstacle",
                     "mean_class_accuracy", "mean_image_miou")
    }  # fmt: skip
    per_class = {
        k: float(np.nanmean([c.per_class_iou.get(k, np.nan) for c in cells])) for k in classes
    }
    return CellResult(
        model=first.model,
        defense=first.defense,
        attack=MEAN_CORRUPTION,
        eps=0.0,
        kind="mean",
        per_class_iou=per_class,
        num_images=first.num_images,
        seconds=0.0,
        train_hash=first.train_hash,
        cell_hash=stable_hash([first.train_hash, MEAN_CORRUPTION, column]),
        seed=first.seed,
        worst_of=sorted({c.attack for c in cells}),
        family="corruption",
        column=column,
        **scores,  # type: ignore[arg-type]
    )
