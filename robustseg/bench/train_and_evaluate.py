"""The bench's work: train one (model, defense) and evaluate one cell (with its gallery).

Under torch.distributed every rank calls these (DDP training, sharded evaluation); rank 0
alone writes the cache.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console

from robustseg._atomic import json_ready
from robustseg._modes import eval_mode
from robustseg.attacks.creation import create_attack
from robustseg.attacks.traits import FITTED_FAMILIES
from robustseg.bench._dataset_level import RunsAttack, dataset_level, has_runs
from robustseg.bench.certified_cells import eval_certified_cell
from robustseg.bench.components import ComponentSpec
from robustseg.bench.families import CERTIFIED, PlannedCell, create_threat
from robustseg.bench.fitted_cells import fit_or_load, save_patch_images
from robustseg.bench.grid import PreparedGrid
from robustseg.engine import distributed as _dist
from robustseg.engine.runtime_scoring import runtime_scorer
from robustseg.metrics import per_image_confusion, predicted_labels, scores_from_confusion
from robustseg.registry import DEFENSES
from robustseg.rundir.gallery import GALLERY_SIZE, GalleryData, save_gallery, select_worst
from robustseg.rundir.store import BenchStore

__all__ = [
    "Cell",
    "bench_attack",
    "capture_gallery",
    "eval_cell",
    "evaluate_attack",
    "train_one",
]

logger = logging.getLogger(__name__)

#: A cached cell: its record and its per-image confusion matrices ``[N, C, C]``.
Cell = tuple[dict[str, Any], np.ndarray]


def bench_attack(prep: PreparedGrid, spec: ComponentSpec | None, eps: float) -> Any:
    """The attack of an L-p cell (``None`` for the clean cell), seeded with the bench's seed,
    with the test split's ignore index and free class
    (:func:`~robustseg.attacks.creation.create_attack`)."""
    if spec is None:
        return None
    return create_attack(spec, eps=eps, data=prep.test_split, seed=prep.config.seed)


def train_one(
    prep: PreparedGrid,
    store: BenchStore,
    model_spec: ComponentSpec,
    defense_spec: ComponentSpec,
    *,
    progress: bool,
    console: Console,
    worker: str | None = None,
) -> dict[str, Any]:
    """Train one (model, defense) into the cache and mark it done.

    Returns:
        The training record (as stored in ``done.json``, without its digest; its
        checkpoint path is relative to the output directory).
    """
    from robustseg.engine import TrainConfig, TrainResult, build_model, prepare_as_is, train
    from robustseg.engine.train_api import BEST

    config = prep.config
    train_hash = prep.keys.train_hash(model_spec, defense_spec)
    console.print(f"[bold]train[/bold] {model_spec.display} / {defense_spec.display}")
    _dist.run_on_main(lambda: store.discard_stale_training(train_hash))  # checkpoint lost
    t0 = time.perf_counter()
    # Seeded initialisation: the same training in any process gives the same model.
    model_args = {**model_spec.args, "num_classes": prep.train_set.num_classes}  # as checked
    model = build_model(model_spec.name, seed=config.seed, **model_args)
    settings = {"epochs": config.epochs, "seed": config.seed, "device": str(prep.device)}
    defense = DEFENSES.create(defense_spec.name, **defense_spec.args)
    if not defense.trains:  # as-is: the given model is the row's checkpoint
        outcome = (
            prepare_as_is(model, store.train_dir(train_hash))
            if _dist.is_main()
            else TrainResult(model=model)
        )
    else:
        outcome = train(
            model,
            defense,
            prep.train_set,
            val_set=prep.val_set,
            config=TrainConfig(**{**settings, **config.train, "progress": progress}),
            out_dir=store.train_dir(train_hash),
        )
    record = {
        "model": model_spec.display,
        "defense": defense_spec.display,
        "train_hash": train_hash,
        "seconds": time.perf_counter() - t0,
        "epochs": outcome.epochs_completed,
        "best_val_miou": outcome.best_metric,
        "checkpoint": (store.train_dir(train_hash).relative_to(store.root) / BEST).as_posix(),
    }
    record.update(_model_info(model))
    if worker is not None:
        record["worker"] = worker
    if _dist.is_main():
        store.finish_training(train_hash, record)
    _dist.barrier()
    return record


def _model_info(model: torch.nn.Module) -> dict[str, Any]:
    """``{"model_info": model.describe()}`` where the model describes where it came from (the
    ``onnx`` entry: its file, converter, parity), else nothing."""
    describe = getattr(model, "describe", None)
    return {"model_info": json_ready(describe())} if callable(describe) else {}


def load_trained(prep: PreparedGrid, store: BenchStore, record: dict[str, Any]) -> torch.nn.Module:
    """The best checkpoint of a finished training, on this process's device."""
    from robustseg.engine import load_model

    model, _ = load_model(store.root / record["checkpoint"], map_location=prep.device)
    return model


def eval_cell(
    prep: PreparedGrid,
    store: BenchStore,
    record: dict[str, Any],
    model: torch.nn.Module,
    cell: PlannedCell,
    *,
    progress: bool,
    console: Console,
    worker: str | None = None,
) -> Cell:
    """Evaluate one cell with the training's best checkpoint and cache it.

    A fitted cell (``universal``, ``patch``) first loads its saved state or fits it on
    the training split (:mod:`robustseg.bench.fitted_cells`); a patch cell also writes the patch
    PNG and the scenes image, a universal cell its perturbation (amplified) as a PNG. The
    gallery cell (:meth:`PreparedGrid.is_gallery_cell`) also captures the report's gallery
    (:func:`capture_gallery`). The cell is written
    last, so a cell in the cache always has its files with it. The scores are
    :func:`evaluate_attack`'s (for ``sea``: with its dataset-level worst case).

    A ``certified`` cell is :func:`~robustseg.bench.certified_cells.eval_certified_cell`'s.

    Returns:
        ``(record, per-image matrices)``.
    """
    if cell.family == CERTIFIED:  # its array: count rows, not confusion matrices
        return eval_certified_cell(prep, store, record, model, cell, console=console, worker=worker)
    console.print(f"  eval {record['model']} / {record['defense']}: {cell.describe()}")
    cell_hash = prep.cell_hash(record["train_hash"], cell)
    attack = create_threat(cell, prep.config.seed, prep.test_split)
    fitted = None
    if cell.family in FITTED_FAMILIES:
        t0 = time.perf_counter()
        fitted = fit_or_load(prep, store, model, attack, cell_hash, save=_dist.is_main())
        fit_seconds = time.perf_counter() - t0
    info, matrices = evaluate_attack(prep, model, attack, progress=progress)
    info.update(family=cell.family, column=float(cell.column))
    if fitted is not None:
        info.update(fitted=fitted, fit_seconds=fit_seconds, fit=attack.fit_info)
    if cell.family == "patch":
        coverage = attack.mean_coverage
        info.update(
            mean_coverage=None if coverage != coverage else coverage, skipped=attack.skipped
        )
    if worker is not None:
        info["worker"] = worker
    if _dist.is_main():
        images: list[Path] = []  # the cell's images: their digests go in its record
        if cell.family == "patch":
            save_patch_images(prep, store, attack, cell_hash)
            images = [store.patch_png(cell_hash), store.scenes_png(cell_hash)]
        elif cell.family == "universal":
            images = [attack.save_image(store.universal_png(cell_hash))]
        # The gallery first: a cell in the cache always has its gallery with it.
        if prep.is_gallery_cell(cell) and cell.attack is not None:
            capture_gallery(prep, store, record, model, cell.attack, cell.column, matrices)
        store.write_cell(cell_hash, info, matrices, images)
    _dist.barrier()
    return info, matrices


def evaluate_attack(
    prep: PreparedGrid, model: torch.nn.Module, attack: Any, *, progress: bool = False
) -> Cell:
    """Score ``model`` on the test split under ``attack`` (``None``: clean), as a cell.

    An attack with several runs (``sea``) is run once: the matrices are its per-image worst
    case, and the record's ``dataset_level`` holds its dataset-level worst case
    (:mod:`robustseg.bench._dataset_level`).

    Returns:
        ``(record, per-image matrices)``: the record has ``seconds`` and ``num_images``.
    """
    from robustseg.engine import evaluate

    t0 = time.perf_counter()
    test_set = prep.test_set
    if has_runs(attack):  # its runs once, for the per-image and dataset-level worst
        attack = RunsAttack(attack, test_set.num_classes, test_set.ignore_index)
    evaluation = evaluate(
        model,
        test_set,
        attack=attack,
        batch_size=prep.config.eval_batch_size,
        device=prep.device,
        progress=progress,
        max_memory=prep.config.max_memory,
    )
    matrices = evaluation.per_image_confusion.cpu().numpy().astype(np.int64)
    info: dict[str, Any] = {
        "seconds": time.perf_counter() - t0,
        "num_images": int(matrices.shape[0]),
    }
    if evaluation.runtime_per_image_confusion is not None:  # score_with: the runtime's count
        runtime = evaluation.runtime_per_image_confusion.cpu().numpy().astype(np.int64)
        info.update(_runtime_fields(prep, evaluation.scored_with, matrices, runtime))
        matrices = runtime
    if isinstance(attack, RunsAttack):
        info["dataset_level"] = dataset_level(
            attack.per_run(), attack.names, test_set.class_names, test_set.free_class
        )
    return info, matrices


def _runtime_fields(
    prep: PreparedGrid, name: str | None, torch_matrices: np.ndarray, runtime: np.ndarray
) -> dict[str, Any]:
    """A runtime-scored cell's record fields: ``scored_with``, ``torch_scores`` (of the
    torch model's matrices) and ``runtime_minus_torch`` (the mIoU difference)."""
    test = prep.test_split
    scores = [
        scores_from_confusion(torch.from_numpy(m.sum(axis=0)), test.class_names, test.free_class)
        for m in (torch_matrices, runtime)
    ]
    return {
        "scored_with": name,
        "torch_scores": {
            "miou": scores[0].miou,
            "pixel_accuracy": scores[0].pixel_accuracy,
            "obstacle_as_free": scores[0].obstacle_as_free,
        },
        "runtime_minus_torch": scores[1].miou - scores[0].miou,
    }


_GALLERY_DIFFERS = (
    "gallery of %s: the recomputed %s predictions of images %s differ from the evaluated "
    "ones: their batch of %d rounds differently from the evaluated batches (a sign step can "
    "flip pixels; docs/reliability.md), or the model or attack is nondeterministic"
)


def capture_gallery(
    prep: PreparedGrid,
    store: BenchStore,
    record: dict[str, Any],
    model: torch.nn.Module,
    attack_spec: ComponentSpec,
    eps: float,
    matrices: np.ndarray,
) -> GalleryData | None:
    """Cache the gallery of an attacked cell: the images it hurt most, attacked again.

    The images with the largest drop of per-image mIoU from the clean cell (read from the
    cache) are attacked again with the same attack and ``sample_ids`` = their dataset
    indices, so the adversarial images are the evaluated ones; a recomputed per-image
    confusion that differs from the cached one is logged as a warning.

    Returns:
        The gallery written, or ``None`` when the clean cell is not cached.
    """
    clean_hash = prep.keys.cell_hash(record["train_hash"], None, 0.0)
    clean = store.cell(clean_hash)
    if clean is None:
        return None
    chosen = select_worst(clean[1], matrices, GALLERY_SIZE)
    indices = [i for i, _, _ in chosen]
    test_set = prep.test_set
    sizes = test_set.item_sizes()
    indices = [i for i in indices if sizes[i] == sizes[indices[0]]]  # one size: one batch
    images = torch.stack([test_set.images[i] for i in indices]).to(prep.device)
    labels = torch.stack([test_set.masks[i] for i in indices]).to(prep.device)
    adv, clean_pred, adv_pred = _predict(
        model, bench_attack(prep, attack_spec, eps), images, labels, indices
    )
    for name, pred, cached in (("clean", clean_pred, clean[1]), ("attacked", adv_pred, matrices)):
        again = per_image_confusion(pred, labels, test_set.num_classes, test_set.ignore_index)
        if not np.array_equal(again.cpu().numpy(), cached[indices]):
            where = f"{record['model']} / {record['defense']}, {attack_spec.display} eps={eps:g}"
            logger.warning(_GALLERY_DIFFERS, where, name, indices, len(indices))
    data = GalleryData(
        attack=attack_spec.display,
        eps=float(eps),
        indices=np.asarray(indices, dtype=np.int64),
        images=images.cpu().numpy().astype(np.float32),
        adv_images=adv.detach().cpu().numpy().astype(np.float32),
        labels=labels.cpu().numpy().astype(np.int64),
        clean_pred=clean_pred.cpu().numpy().astype(np.int64),
        adv_pred=adv_pred.cpu().numpy().astype(np.int64),
        clean_miou=np.asarray([c for _, c, _ in chosen], dtype=np.float64),
        adv_miou=np.asarray([a for _, _, a in chosen], dtype=np.float64),
    )
    save_gallery(store.root, prep.keys.cell_hash(record["train_hash"], attack_spec, eps), data)
    return data


def _predict(
    model: torch.nn.Module,
    attack: Any,
    images: torch.Tensor,
    labels: torch.Tensor,
    indices: list[int],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(adversarial images, clean prediction, adversarial prediction)`` in eval mode; the
    predictions are the deployed runtime's where the model is scored on one (as its cells)."""
    scorer = runtime_scorer(model)
    with eval_mode(model):
        adv = attack(model, images, labels, sample_ids=indices) if indices else images
        score = scorer if scorer is not None else model
        with torch.no_grad():
            return adv.detach(), predicted_labels(score(images)), predicted_labels(score(adv))
