"""Bench results assembled from the cache: every cell of the grid that is there, in order.

Every score of a cell comes from its cached per-image confusion matrices ``[N, C, C]``:
the dataset-level mIoU, per-class IoU, aAcc and mAcc from their sum, the mean per-image mIoU
from the matrices themselves. A cell record carrying ``"dataset_level": {"miou", "runs",
"chosen"}`` (an attack of several runs, such as ``sea``) gives ``dataset_level_miou``.
"""

from __future__ import annotations

import time
from dataclasses import fields
from typing import Any

import numpy as np
import torch

from robustseg._provenance import library_versions, machine_info, stable_hash
from robustseg.bench.config import ComponentSpec
from robustseg.bench.grid import PreparedGrid
from robustseg.bench.results import WORST_CASE, BenchResults, CellResult, TrainingRecord
from robustseg.bench.sanity import run_sanity_checks
from robustseg.bench.store import BenchStore
from robustseg.bench.units import Cell
from robustseg.datasets.base import SegDataset
from robustseg.metrics import mean_image_miou, per_image_miou, scores_from_confusion

__all__ = ["assemble"]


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
    )
    for model_spec, defense_spec in prep.blocks():
        train_hash = prep.keys.train_hash(model_spec, defense_spec)
        record = store.training_record(train_hash)
        if record is None:
            continue
        names = {f.name for f in fields(TrainingRecord)}
        results.trainings.append(TrainingRecord(**{k: record[k] for k in names if k in record}))
        cells: dict[tuple[str, float], Cell] = {}
        for attack_spec, eps in prep.cell_plan():
            cell_hash = prep.keys.cell_hash(train_hash, attack_spec, eps)
            cached = store.cell(cell_hash)
            if cached is None:
                continue
            key = ("clean" if attack_spec is None else attack_spec.display, eps)
            cells[key] = cached
            names_of = [a.display for a in config.attacks] if attack_spec is None else [key[0]]
            labels = (model_spec, defense_spec, train_hash, cell_hash)
            results.cells += _cell_results(prep, key, cached, names_of, labels)
        results.cells += _worst_case(prep, cells, model_spec, defense_spec, train_hash)
    present = {c.key for c in results.cells}
    results.missing = [
        f"{m.display}/{d.display}/{a}/{e:g}"
        for m in config.models
        for d in config.defenses
        for a in results.attacks
        for e in config.eps
        if f"{m.display}/{d.display}/{a}/{e:g}" not in present
    ]
    results.seconds = {"total": time.perf_counter() - started, **seconds}
    results.sanity = run_sanity_checks(results)
    return results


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


def _cell_results(
    prep: PreparedGrid,
    key: tuple[str, float],
    cached: Cell,
    attacks: list[str],
    labels: tuple[ComponentSpec, ComponentSpec, str, str],
) -> list[CellResult]:
    """One record per attack row (the clean cell is the eps-0 column of every row)."""
    record, matrices = cached
    model, defense, train_hash, cell_hash = labels
    scores = _scores(matrices, prep.test_split)
    return [
        CellResult(
            model=model.display,
            defense=defense.display,
            attack=name,
            eps=key[1],
            kind="clean" if key[0] == "clean" else "attack",
            num_images=record["num_images"],
            seconds=record["seconds"],
            train_hash=train_hash,
            cell_hash=cell_hash,
            seed=prep.config.seed,
            dataset_level_miou=_dataset_level_miou(record),
            **scores,
        )
        for name in attacks
    ]


def _worst_case(
    prep: PreparedGrid,
    cells: dict[tuple[str, float], Cell],
    model: ComponentSpec,
    defense: ComponentSpec,
    train_hash: str,
) -> list[CellResult]:
    """Per image, the prediction under whichever attack hurt it most (lowest per-image mIoU).

    Every cell of the row, the clean one included, names the attacks it is the worst case of.
    """
    config = prep.config
    if len(config.attacks) < 2:
        return []
    worst_of = [a.display for a in config.attacks]
    out = []
    for eps in config.eps:
        keys = [("clean", 0.0)] if eps == 0 else [(a.display, eps) for a in config.attacks]
        if any(key not in cells for key in keys):
            continue  # an incomplete cache: the missing cells are reported
        per_attack = np.stack([cells[key][1] for key in keys])  # [A, N, C, C]
        scores = per_image_miou(torch.from_numpy(per_attack)).numpy()  # [A, N]
        worst = np.nan_to_num(scores, nan=np.inf).argmin(axis=0)
        chosen = per_attack[worst, np.arange(per_attack.shape[1])]
        out.append(
            CellResult(
                model=model.display,
                defense=defense.display,
                attack=WORST_CASE,
                eps=eps,
                kind="clean" if eps == 0 else WORST_CASE,
                num_images=int(chosen.shape[0]),
                seconds=0.0,
                train_hash=train_hash,
                cell_hash=stable_hash([train_hash, WORST_CASE, eps]),
                seed=config.seed,
                worst_of=list(worst_of),
                **_scores(chosen, prep.test_split),
            )
        )
    return out
