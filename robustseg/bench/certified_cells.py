"""The bench's ``certified`` cells: certify the test split, cache the counts, score them.

A cell (one training, one ``sigma``) certifies every test image with ``segcertify``
(:mod:`robustseg.certify.segcertify`) at the config's radii, the noise seeded by the
bench's seed and each image's index in the test split (``sample_ids``), in batches of
same-size images (``eval_batch_size`` images, and noisy samples per forward pass) under
``max_memory``; it caches the rows of :func:`~robustseg.bench.certified_counts.count_rows`.
:func:`certified_records` turns a cached cell into one
:class:`~robustseg.rundir.records.CertifiedCell` per radius of the config, recomputing the
certified counts from the rows (so a radius added later needs no new samples).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch
from rich.console import Console

from robustseg._modes import eval_mode
from robustseg.bench.certified_counts import ROW_FIELDS, certified_counts, count_rows
from robustseg.bench.components import ComponentSpec
from robustseg.bench.families import PlannedCell, create_threat
from robustseg.bench.grid import PreparedGrid
from robustseg.certify.metrics import certified_scores
from robustseg.engine import distributed as _dist
from robustseg.rundir.records import CertifiedCell
from robustseg.rundir.store import BenchStore

__all__ = ["certified_records", "eval_certified_cell", "same_size_batches"]


def same_size_batches(sizes: list[tuple[int, int]], batch_size: int) -> list[list[int]]:
    """Consecutive indices in batches of at most ``batch_size`` images of one size.

    Example:
        >>> same_size_batches([(8, 8), (8, 8), (4, 4), (8, 8)], 3)
        [[0, 1], [2], [3]]
    """
    batches: list[list[int]] = []
    for index, size in enumerate(sizes):
        last = batches[-1] if batches else None
        if last is not None and len(last) < batch_size and sizes[last[0]] == size:
            last.append(index)
        else:
            batches.append([index])
    return batches


def _certify_split(prep: PreparedGrid, model: torch.nn.Module, cell: PlannedCell) -> Any:
    """Certify every test image: ``(info, rows)``."""
    config, test_set = prep.config, prep.test_set
    assert config.certify is not None
    certifier = create_threat(cell, config.seed, prep.test_split)
    t0, rows, reach = time.perf_counter(), [], math.inf
    with eval_mode(model):
        for batch in same_size_batches(test_set.item_sizes(), config.eval_batch_size):
            images = torch.stack([test_set.images[i] for i in batch]).to(prep.device)
            labels = torch.stack([test_set.masks[i] for i in batch])
            result = certifier(
                model,
                images,
                radius=config.certify["radii"],
                sample_ids=batch,
                seed=config.seed,
                batch_size=config.eval_batch_size,
                max_memory=config.max_memory,
            )
            reach = min(reach, result.max_radius)
            rows.append(
                count_rows(
                    result.majority.cpu(),
                    result.counts.cpu(),
                    labels,
                    batch,
                    num_classes=test_set.num_classes,
                    n=certifier.n,
                    ignore_index=test_set.ignore_index,
                )
            )
    info = {
        "seconds": time.perf_counter() - t0,
        "num_images": len(test_set),
        "num_classes": test_set.num_classes,
        "certifier": certifier.describe(),
        "rows": list(ROW_FIELDS),
        "max_radius": reach if math.isfinite(reach) else None,
    }
    return info, np.concatenate(rows) if rows else np.zeros((0, len(ROW_FIELDS)), np.int64)


def eval_certified_cell(
    prep: PreparedGrid,
    store: BenchStore,
    record: dict[str, Any],
    model: torch.nn.Module,
    cell: PlannedCell,
    *,
    console: Console,
    worker: str | None = None,
) -> tuple[dict[str, Any], np.ndarray]:
    """Certify the test split for one cell and cache it (the main rank certifies; under
    torch.distributed the others get its result).

    Returns:
        ``(record, rows)`` as cached.
    """
    console.print(f"  certify {record['model']} / {record['defense']}: {cell.describe()}")
    cell_hash = prep.cell_hash(record["train_hash"], cell)

    def run() -> tuple[dict[str, Any], np.ndarray]:
        info, rows = _certify_split(prep, model, cell)
        info.update(family=cell.family, column=float(cell.column))
        if worker is not None:
            info["worker"] = worker
        store.write_cell(cell_hash, info, rows)
        return info, rows

    return _dist.run_on_main(run)


def certified_records(
    prep: PreparedGrid,
    cell: PlannedCell,
    cached: tuple[dict[str, Any], np.ndarray],
    labels: tuple[ComponentSpec, ComponentSpec, str, str],
) -> list[CertifiedCell]:
    """One record per radius of the config, from a cached certified cell."""
    assert prep.config.certify is not None and cell.attack is not None
    record, rows = cached
    model, defense, train_hash, cell_hash = labels
    test, args = prep.test_split, cell.attack.args
    radii = prep.config.certify["radii"]
    counts, smoothed = certified_counts(
        rows,
        num_images=int(record["num_images"]),
        num_classes=test.num_classes,
        n=int(args["n"]),
        sigma=cell.column,
        alpha=float(args["alpha"]),
        correction=str(args["correction"]),
        radii=radii,
    )
    out = []
    for radius, matrix in zip(radii, counts, strict=True):
        scores = certified_scores(
            matrix.sum(dim=0),
            radius=radius,
            smoothed=smoothed.sum(dim=0),
            class_names=test.class_names,
            free_class=test.free_class,
        )
        out.append(
            CertifiedCell(
                model=model.display,
                defense=defense.display,
                sigma=float(cell.column),
                radius=float(radius),
                certified_miou=scores.certified_miou,
                certified_per_class_iou=scores.certified_per_class_iou,
                certified_pixel_accuracy=scores.certified_pixel_accuracy,
                abstain_rate=scores.abstain_rate,
                certified_obstacle_as_free=scores.certified_obstacle_as_free,
                certified_free_recall=scores.certified_free_recall,
                obstacle_as_free_bound=scores.obstacle_as_free_bound,
                smoothed_miou=scores.smoothed_miou,
                num_images=int(record["num_images"]),
                num_pixels=scores.num_pixels,
                max_radius=record.get("max_radius"),
                certifier=dict(record.get("certifier", {})),
                seconds=float(record["seconds"]),
                train_hash=train_hash,
                cell_hash=cell_hash,
                seed=prep.config.seed,
            )
        )
    return out
