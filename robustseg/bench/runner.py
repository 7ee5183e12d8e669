"""The bench runner: train each (model, defense) once, evaluate every (attack, eps) cell.

Call it from Python as other teams' pipelines do::

    from robustseg.bench import BenchConfig, run_bench
    results = run_bench(BenchConfig(out=Path("runs/x"), epochs=3))
    rows, eps, values = results.matrix("segformer", "pgd")

Each training and each cell is cached under a hash of everything that determines it (see
:mod:`robustseg.bench.store`), so a rerun, an interrupted run or a run with more eps values
redoes nothing that is finished.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, fields, replace
from functools import partial
from typing import Any

import numpy as np
import torch
from rich.console import Console

from robustseg._provenance import library_versions, machine_info, stable_hash
from robustseg.bench._data import InMemoryDataset, build_split
from robustseg.bench.config import BenchConfig, ComponentSpec
from robustseg.bench.html import write_html_report
from robustseg.bench.report import write_reports
from robustseg.bench.results import WORST_CASE, BenchResults, CellResult, TrainingRecord
from robustseg.bench.sanity import run_sanity_checks
from robustseg.bench.store import BenchStore
from robustseg.datasets.base import SegDataset
from robustseg.engine import distributed as _dist
from robustseg.engine.training import BEST
from robustseg.metrics import scores_from_confusion
from robustseg.registry import ATTACKS, DATASETS, DEFENSES, MODELS, check_arguments

__all__ = ["Prepared", "eval_cell", "prepare", "run_bench", "train_block"]

logger = logging.getLogger(__name__)


def _versions_key() -> dict[str, Any]:
    # Library versions belong in every hash: a new torch or transformers may change results.
    return {k: v for k, v in library_versions().items() if k != "torchattacks"}


class _Grid:
    """The hashed identities of the grid's trainings and cells."""

    def __init__(
        self,
        config: BenchConfig,
        train_set: SegDataset,
        val_set: SegDataset | None,
        test_set: SegDataset,
    ) -> None:
        self.config = config
        self.versions = _versions_key()
        self.data_key = {
            "dataset": config.dataset,
            "dataset_args": dict(config.dataset_args),
            "data_root": config.data_root,
            "image_size": config.image_size,
            "train": train_set.describe(),
            "val": val_set.describe() if val_set is not None else None,
            "max_train_items": config.max_train_items,
        }
        self.test_key = {"test": test_set.describe(), "max_test_items": config.max_test_items}

    def train_hash(self, model: ComponentSpec, defense: ComponentSpec) -> str:
        return stable_hash(
            {
                "data": self.data_key,
                "model": {"name": model.name, "args": dict(model.args)},
                "defense": {"name": defense.name, "args": dict(defense.args)},
                "epochs": self.config.epochs,
                "train": dict(self.config.train),
                "seed": self.config.seed,
                "versions": self.versions,
            }
        )

    def cell_hash(self, train_hash: str, attack: ComponentSpec | None, eps: float) -> str:
        return stable_hash(
            {
                "train_hash": train_hash,
                "test": self.test_key,
                "attack": None
                if attack is None
                else {"name": attack.name, "args": dict(attack.args)},
                "eps": eps,
                "seed": self.config.seed,
                "versions": self.versions,
            }
        )


@dataclass
class Prepared:
    """What every worker of one bench config builds first: data, hashes, device."""

    config: BenchConfig
    train_set: SegDataset
    val_set: SegDataset | None
    test_set: SegDataset
    grid: _Grid
    config_hash: str
    device: torch.device

    def blocks(self) -> list[tuple[ComponentSpec, ComponentSpec]]:
        """The (model, defense) trainings in grid order."""
        return [(m, d) for m in self.config.models for d in self.config.defenses]

    def cell_plan(self) -> list[tuple[ComponentSpec | None, float]]:
        """The cells of one training: clean first, then every (attack, eps > 0)."""
        return [(None, 0.0)] + [
            (a, e) for a in self.config.attacks for e in self.config.eps if e > 0
        ]


def prepare(config: BenchConfig) -> Prepared:
    """Check names, build the datasets and the hashes of a bench config.

    Raises:
        ConfigError: unknown names or bad arguments.
        DataError: unreadable data.
    """
    from robustseg.engine import resolve_device

    _dist.init()
    device = _dist.resolve_device(resolve_device(config.device))
    # Fail on unknown names and bad arguments (steps=0, lam=-1, ...) before any work starts,
    # not hours later when the first cell needs the attack.
    for spec in config.models:
        kwargs = {"num_classes": 2, **spec.args}  # the dataset's num_classes comes later
        check_arguments(MODELS.get(spec.name), kwargs, what=f"model '{spec.name}'")
    for spec in config.defenses:
        DEFENSES.create(spec.name, **spec.args)
    for spec in config.attacks:
        for eps in (e for e in config.eps if e > 0):
            ATTACKS.create(spec.name, **{"seed": config.seed, **spec.args, "eps": eps})

    train_set = build_split(config, config.train_split, train=True)
    val_set = None
    if config.val_split and config.val_split in getattr(DATASETS.get(config.dataset), "splits", ()):
        val_set = build_split(config, config.val_split, train=False)
    elif config.val_split:
        logger.warning(
            "dataset %s has no split '%s': training without validation (no early stopping)",
            config.dataset,
            config.val_split,
        )
    test_set = InMemoryDataset.from_dataset(build_split(config, config.test_split, train=False))
    grid = _Grid(config, train_set, val_set, test_set)
    config_hash = stable_hash({"config": config.to_dict(), "versions": grid.versions})
    return Prepared(config, train_set, val_set, test_set, grid, config_hash, device)


def train_block(
    prep: Prepared,
    store: BenchStore,
    model_spec: ComponentSpec,
    defense_spec: ComponentSpec,
    *,
    progress: bool,
    console: Console,
    worker: str | None = None,
) -> dict[str, Any]:
    """Train one (model, defense) into the cache and mark it done (rank 0 writes).

    Under torch.distributed every rank calls this (DDP training).

    Returns:
        The training record (as stored in ``done.json``).
    """
    from robustseg.engine import TrainConfig, build_model, train

    config = prep.config
    train_hash = prep.grid.train_hash(model_spec, defense_spec)
    console.print(f"[bold]train[/bold] {model_spec.display} / {defense_spec.display}")
    t0 = time.perf_counter()
    # Seeded initialisation: the same training in any process gives the same model.
    model = build_model(
        model_spec.name,
        num_classes=prep.train_set.num_classes,
        seed=config.seed,
        **model_spec.args,
    )
    defense = DEFENSES.create(defense_spec.name, **defense_spec.args)
    train_config = TrainConfig(
        **{
            "epochs": config.epochs,
            "seed": config.seed,
            "device": str(prep.device),
            **config.train,
        }
    )
    outcome = train(
        model,
        defense,
        prep.train_set,
        val_set=prep.val_set,
        config=replace(train_config, progress=progress),
        out_dir=store.train_dir(train_hash),
    )
    record = {
        "model": model_spec.display,
        "defense": defense_spec.display,
        "train_hash": train_hash,
        "seconds": time.perf_counter() - t0,
        "epochs": outcome.epochs_completed,
        "best_val_miou": outcome.best_metric,
        "checkpoint": str(store.train_dir(train_hash).relative_to(config.out) / BEST),
    }
    if _dist.is_main():
        store.finish_training(
            train_hash, record if worker is None else {**record, "worker": worker}
        )
    _dist.barrier()
    return record


def eval_cell(
    prep: Prepared,
    store: BenchStore,
    record: dict[str, Any],
    model: torch.nn.Module | None,
    attack_spec: ComponentSpec | None,
    eps: float,
    *,
    progress: bool,
    console: Console,
    worker: str | None = None,
) -> tuple[tuple[dict[str, Any], np.ndarray], torch.nn.Module]:
    """Evaluate one cell with the training's best checkpoint and cache it (rank 0 writes).

    Under torch.distributed every rank calls this (sharded evaluation).

    Args:
        prep: the prepared config.
        store: the cache.
        record: the training record.
        model: the loaded checkpoint, or ``None`` to load it.
        attack_spec: the attack (``None`` for the clean cell).
        eps: its eps.
        progress: show a progress bar.
        console: where to print.
        worker: recorded in the cell record as the worker that computed it.

    Returns:
        ``((record, per-image matrices), model)``.
    """
    from robustseg.engine import evaluate, load_model

    config = prep.config
    if model is None:
        model, _ = load_model(config.out / record["checkpoint"], map_location=prep.device)
    attack = (
        None
        if attack_spec is None
        else ATTACKS.create(
            attack_spec.name,
            **{"seed": config.seed, **attack_spec.args, "eps": eps},
        )
    )
    what = "clean" if attack_spec is None else f"{attack_spec.display} eps={eps:g}"
    console.print(f"  eval {record['model']} / {record['defense']}: {what}")
    t0 = time.perf_counter()
    evaluation = evaluate(
        model,
        prep.test_set,
        attack=attack,
        batch_size=config.eval_batch_size,
        device=prep.device,
        progress=progress,
    )
    seconds = time.perf_counter() - t0
    matrices = evaluation.per_image_confusion.cpu().numpy().astype(np.int64)
    info: dict[str, Any] = {"seconds": seconds, "num_images": int(matrices.shape[0])}
    if worker is not None:
        info["worker"] = worker
    if _dist.is_main():
        cell_hash = prep.grid.cell_hash(record["train_hash"], attack_spec, eps)
        store.write_cell(cell_hash, info, matrices)
    _dist.barrier()
    return (info, matrices), model


def run_bench(
    config: BenchConfig,
    *,
    overwrite: bool = False,
    progress: bool = True,
    console: Console | None = None,
    merge: bool = False,
) -> BenchResults:
    """Run (or resume) a bench grid and write its reports to ``config.out``.

    Under ``torchrun`` every rank calls this: trainings use DDP, evaluations are sharded,
    rank 0 alone reads the cache (its answers are broadcast) and writes. Several
    independent workers on one output directory are :mod:`robustseg.bench.workers`.

    Args:
        config: the grid (see :class:`~robustseg.bench.config.BenchConfig`).
        overwrite: replace reports of a different config in ``config.out`` (the cache is
            kept and reused where identical).
        progress: show progress bars and print the matrices.
        console: where to print (default: a new rich console).
        merge: only assemble the reports from the cache (after ``--shard`` runs): nothing
            is trained or evaluated; what is not cached is listed in ``results.missing``.

    Returns:
        The :class:`~robustseg.bench.results.BenchResults`, also written to results.json.

    Raises:
        ConfigError: unknown names, bad arguments, or an output directory of another config.
        DataError: unreadable data.
    """
    started = time.perf_counter()
    prep = prepare(config)
    main = _dist.is_main()
    progress = progress and main
    console = console or Console(quiet=not progress)
    grid = prep.grid
    store = BenchStore(config.out)
    _dist.run_on_main(lambda: store.claim(config.to_dict(), prep.config_hash, overwrite=overwrite))
    results = BenchResults(
        config=config.to_dict(),
        config_hash=prep.config_hash,
        versions=library_versions(),
        machine=machine_info(),
    )
    timing = {"train": 0.0, "eval": 0.0}

    for model_spec, defense_spec in prep.blocks():
        train_hash = grid.train_hash(model_spec, defense_spec)
        record = _dist.run_on_main(partial(store.training_record, train_hash))
        if record is None and merge:
            continue
        if record is None:
            record = train_block(
                prep, store, model_spec, defense_spec, progress=progress, console=console
            )
            timing["train"] += record["seconds"]
        results.trainings.append(TrainingRecord(**_training_fields(record)))

        # Cells are scored with the recorded (best) checkpoint, fresh run or resumed.
        model = None
        cells: dict[tuple[str, float], tuple[dict[str, Any], np.ndarray]] = {}
        for attack_spec, eps in prep.cell_plan():
            cell_hash = grid.cell_hash(train_hash, attack_spec, eps)
            cached = _dist.run_on_main(partial(store.cell, cell_hash))
            if cached is None and merge:
                continue
            if cached is None:
                cached, model = eval_cell(
                    prep,
                    store,
                    record,
                    model,
                    attack_spec,
                    eps,
                    progress=progress,
                    console=console,
                )
                timing["eval"] += cached[0]["seconds"]
            key = ("clean" if attack_spec is None else attack_spec.display, eps)
            cells[key] = cached
            results.cells.extend(
                _cell_results(
                    key,
                    cached,
                    model_spec,
                    defense_spec,
                    config,
                    train_hash,
                    cell_hash,
                    prep.test_set,
                )
            )
        results.cells.extend(
            _worst_case(cells, model_spec, defense_spec, config, train_hash, prep.test_set)
        )
        if main:
            _write(results, store, config, timing, started, final=False)
    if main:
        results = _write(results, store, config, timing, started, final=True)
        write_html_report(store.root)
    else:
        results = _write(results, store, config, timing, started, final=False, save=False)
    _dist.barrier()
    return results


def _training_fields(record: dict[str, Any]) -> dict[str, Any]:
    names = {f.name for f in fields(TrainingRecord)}
    return {k: v for k, v in record.items() if k in names}


def _scores_record(matrix: np.ndarray, test_set: SegDataset) -> dict[str, Any]:
    scores = scores_from_confusion(
        torch.from_numpy(matrix), test_set.class_names, test_set.free_class
    )
    return {
        "miou": scores.miou,
        "per_class_iou": scores.per_class_iou,
        "pixel_accuracy": scores.pixel_accuracy,
        "obstacle_as_free": scores.obstacle_as_free,
        "free_as_obstacle": scores.free_as_obstacle,
    }


def _cell_results(
    key: tuple[str, float],
    cached: tuple[dict[str, Any], np.ndarray],
    model: ComponentSpec,
    defense: ComponentSpec,
    config: BenchConfig,
    train_hash: str,
    cell_hash: str,
    test_set: SegDataset,
) -> list[CellResult]:
    record, matrices = cached
    scores = _scores_record(matrices.sum(axis=0), test_set)
    attack, eps = key
    # The clean cell is the eps-0 column of every attack's row.
    attacks = [a.display for a in config.attacks] if attack == "clean" else [attack]
    return [
        CellResult(
            model=model.display,
            defense=defense.display,
            attack=name,
            eps=eps,
            kind="clean" if attack == "clean" else "attack",
            num_images=record["num_images"],
            seconds=record["seconds"],
            train_hash=train_hash,
            cell_hash=cell_hash,
            seed=config.seed,
            **scores,
        )
        for name in attacks
    ]


def _worst_case(
    cells: dict[tuple[str, float], tuple[dict[str, Any], np.ndarray]],
    model: ComponentSpec,
    defense: ComponentSpec,
    config: BenchConfig,
    train_hash: str,
    test_set: SegDataset,
) -> list[CellResult]:
    """Per image, the prediction under whichever attack hurt it most (lowest per-image mIoU)."""
    if len(config.attacks) < 2:
        return []
    from robustseg.metrics import per_image_miou

    out = []
    for eps in config.eps:
        keys = [("clean", 0.0)] if eps == 0 else [(a.display, eps) for a in config.attacks]
        if any(key not in cells for key in keys):
            continue  # a merge of an incomplete cache: the missing cells are reported
        stacked = [cells[key][1] for key in keys]
        per_attack = np.stack(stacked)  # [A, N, C, C]
        scores = per_image_miou(torch.from_numpy(per_attack)).numpy()  # [A, N]
        scores = np.nan_to_num(scores, nan=np.inf)
        worst = scores.argmin(axis=0)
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
                **_scores_record(chosen.sum(axis=0), test_set),
            )
        )
    return out


def _write(
    results: BenchResults,
    store: BenchStore,
    config: BenchConfig,
    timing: dict[str, float],
    started: float,
    *,
    final: bool,
    save: bool = True,
) -> BenchResults:
    present = {c.key for c in results.cells}
    expected = [
        f"{m.display}/{d.display}/{a}/{e:g}"
        for m in config.models
        for d in config.defenses
        for a in results.attacks
        for e in config.eps
    ]
    results.missing = [k for k in expected if k not in present]
    results.seconds = {"total": time.perf_counter() - started, **timing}
    results.sanity = run_sanity_checks(results)
    if not save:
        return results
    if final:
        write_reports(results, store.root)
    else:
        from robustseg._atomic import atomic_write_json

        atomic_write_json(store.root / "results.json", results.to_dict())
    return results
