"""BenchResults built directly (no bench run): small grids for fast report tests."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from robustseg.rundir.gallery import GalleryData
from robustseg.rundir.records import WORST_CASE, CellResult, TrainingRecord
from robustseg.rundir.results import BenchResults

CLASS_NAMES = ("obstacle", "free")


def component(name: str, label: str | None = None, **args: Any) -> dict[str, Any]:
    return {"name": name, "label": label or name, "args": args}


def make_results(
    scores: Mapping[tuple[str, str, str, float], float],
    *,
    models: Sequence[dict[str, Any]] = (component("segformer"),),
    defenses: Sequence[dict[str, Any]] = (component("none"), component("at")),
    attacks: Sequence[dict[str, Any]] = (component("pgd"),),
    eps: Sequence[float] = (0.0, 0.01, 0.03),
    trained: bool = True,
) -> BenchResults:
    """Results whose cells are ``scores[(model, defense, attack, eps)] = miou``.

    The clean (eps 0) score of a (model, defense) is keyed under any attack and repeated
    under every attack row (``worst-case`` included), as the bench does. The other scores
    follow from mIoU (:func:`scores_of`); a ``worst-case`` cell names the listed attacks in
    ``worst_of``.
    """
    config = {
        "dataset": "synthetic-indoor",
        "dataset_args": {},
        "test_split": "test",
        "train_split": "train",
        "val_split": "",
        "image_size": 32,
        "seed": 7,
        "models": list(models),
        "defenses": list(defenses),
        "attacks": list(attacks),
        "eps": list(eps),
        "epochs": 1,
        "train": {"batch_size": 8},
        "device": "cpu",
    }
    results = BenchResults(config=config, config_hash="c0ffee")
    for (model, defense, attack, e), miou in scores.items():
        rows = results.attacks if e == 0 else [attack]
        for row in rows:
            results.cells.append(_cell(model, defense, row, e, miou))
    for cell in results.cells:
        if cell.attack == WORST_CASE:
            cell.worst_of = [a for a in results.attacks if a != WORST_CASE]
    if trained:
        results.trainings = [
            TrainingRecord(
                m, d, f"t-{m}-{d}", 1.5, 1, 0.5, f"cache/train/t-{m}-{d}/best.safetensors"
            )
            for m in results.models
            for d in results.defenses
        ]
    return results


def scores_of(miou: float) -> dict[str, float]:
    """The scores beside mIoU of a factory cell: aAcc = mIoU, mAcc and the mean per-image
    mIoU a little below (distinct numbers, so a test sees which one a table shows)."""
    return {
        "pixel_accuracy": miou,
        "mean_class_accuracy": round(miou - 0.011, 6),
        "mean_image_miou": round(miou - 0.022, 6),
    }


def make_diagnostic(passed: bool = False, **changes: Any) -> dict[str, Any]:
    """A record of ``BenchResults.diagnostics`` (a failed more-iterations check by default)."""
    record: dict[str, Any] = {
        "model": "segformer",
        "defense": "at",
        "check": "more-iterations",
        "eps": 0.01,
        "value": 0.741,
        "reference": 0.789,
        "passed": passed,
        "message": "twice the iterations lower mIoU by 0.048: the attack had not converged",
    }
    return {**record, **changes}


def _cell(model: str, defense: str, attack: str, eps: float, miou: float) -> CellResult:
    kind = "clean" if eps == 0 else (WORST_CASE if attack == WORST_CASE else "attack")
    return CellResult(
        model=model,
        defense=defense,
        attack=attack,
        eps=eps,
        kind=kind,
        miou=miou,
        per_class_iou={name: miou for name in CLASS_NAMES},
        obstacle_as_free=round(1 - miou, 6),
        free_as_obstacle=round((1 - miou) / 2, 6),
        num_images=4,
        seconds=0.25,
        train_hash=f"t-{model}-{defense}",
        cell_hash=f"c-{model}-{defense}-{attack}-{eps:g}",
        seed=7,
        **scores_of(miou),
    )


def make_gallery(count: int = 3, side: int = 8, seed: int = 0) -> GalleryData:
    """A gallery of ``count`` random images (two classes, some ignored pixels), worst first."""
    rng = np.random.default_rng(seed)
    images = rng.random((count, 3, side, side), dtype=np.float32)
    delta = rng.uniform(-0.01, 0.01, images.shape).astype(np.float32)
    labels = rng.integers(0, 2, (count, side, side)).astype(np.int64)
    labels[:, 0, :2] = 255
    return GalleryData(
        attack="pgd",
        eps=0.01,
        indices=np.array([5, 2, 7][:count], dtype=np.int64),
        images=images,
        adv_images=np.clip(images + delta, 0, 1),
        labels=labels,
        clean_pred=rng.integers(0, 2, (count, side, side)).astype(np.int64),
        adv_pred=rng.integers(0, 2, (count, side, side)).astype(np.int64),
        clean_miou=np.array([0.9, 0.8, 0.7][:count]),
        adv_miou=np.array([0.1, 0.3, 0.6][:count]),
    )
