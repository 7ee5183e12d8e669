"""The training loop: :func:`train` and :class:`TrainResult`.

SGD with momentum and weight decay, a poly learning-rate schedule updated every step, early
stopping on the clean validation mIoU, automatic device choice, optional mixed precision and
channels-last, every RNG seeded, a rich progress bar with the loss terms, per-epoch metrics in
``out_dir/metrics.jsonl`` and checkpoints in ``out_dir``:

===============================  =====================================================
``last.safetensors``             the model after the last completed epoch (+ ``.json``)
``last.state.safetensors``       optimizer, gradient scaler and step counter of that epoch
``previous.state.safetensors``   the same of the epoch before (so a kill between writing
                                 the state and ``last.safetensors`` can still resume)
``best.safetensors``             the model of the best epoch (+ ``best.json``): highest
                                 clean validation mIoU, or the last epoch without val set
``metrics.jsonl``                one JSON line per completed epoch (``skipped_steps``:
                                 steps the mixed-precision gradient scaler skipped)
===============================  =====================================================

Resume: calling :func:`train` again with the same ``out_dir`` and the same configuration
(model spec, defense, datasets, train config: everything but device, workers and logging)
continues after the last completed epoch; a different configuration raises
:class:`~robustseg.errors.CheckpointError` and nothing is overwritten. Randomness is seeded
per epoch from ``(seed, epoch)`` (python, numpy, torch, the data order, and the attack's
``sample_ids = epoch * len(train_set) + index``), so a resumed run equals an uninterrupted
one. A KeyboardInterrupt mid-epoch leaves the checkpoint of the last completed epoch.

Distributed (``torchrun``, see :mod:`robustseg.engine.distributed`): every rank calls
:func:`train`; the objective runs inside ``DistributedDataParallel`` (gradients averaged over
the ranks), ``config.batch_size`` is the *global* batch (a multiple of ``WORLD_SIZE``) and
each rank takes its slice of every single-process batch
(:class:`~robustseg.engine.distributed.ShardedBatchSampler`) with the same ``sample_ids``, so
the attacks see the same per-image seeds as in one process. BatchNorm becomes SyncBatchNorm
on CUDA; on CPU (gloo) it stays per-rank BatchNorm (statistics of the local batch; rank 0's
running statistics are broadcast). Rank 0 alone resumes, writes checkpoints and
``metrics.jsonl``; its decisions and the optimizer state are broadcast.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import Dataset

from robustseg._atomic import make_dirs
from robustseg.engine import distributed as _dist
from robustseg.engine._io import (
    atomic_write_text,
    config_hash,
    dumps,
    read_safetensors,
    write_safetensors,
)
from robustseg.engine._progress import ProgressBar, format_terms
from robustseg.engine._runtime import (
    autocast,
    derive_seed,
    make_loader,
    resolve_device,
    seed_everything,
)
from robustseg.engine.checkpoint import load_state, model_metadata, read_metadata, save_model
from robustseg.engine.config import TrainConfig
from robustseg.engine.evaluation import evaluate
from robustseg.errors import CheckpointError, ConfigError, NumericalError

__all__ = [
    "BEST",
    "LAST",
    "METRICS",
    "PREVIOUS_STATE",
    "STATE",
    "TrainResult",
    "scaler_step",
    "train",
]

logger = logging.getLogger(__name__)

LAST = "last.safetensors"
STATE = "last.state.safetensors"
PREVIOUS_STATE = "previous.state.safetensors"
BEST = "best.safetensors"
METRICS = "metrics.jsonl"


@dataclass
class TrainResult:
    """What :func:`train` did.

    Attributes:
        model: the trained model (the state after the last completed epoch; the best
            epoch's weights are in ``best_checkpoint``).
        history: one record per completed epoch (also of earlier, resumed-from calls):
            ``epoch``, ``steps``, ``lr``, ``seconds``, ``train`` (mean of each loss term),
            and ``val_miou`` / ``val_pixel_accuracy`` with a validation set.
        epochs_completed: epochs completed in total.
        best_epoch: the epoch (1-based) of the best validation mIoU (the last epoch without a
            validation set).
        best_metric: that mIoU (``None`` without a validation set).
        stopped_early: whether early stopping ended the run.
        resumed_from: epochs that were already completed when this call started.
        config_hash: the hash identifying the configuration.
        out_dir: the output folder, or ``None``.
        seconds: wall time of this call.
    """

    model: nn.Module
    history: list[dict[str, Any]] = field(default_factory=list)
    epochs_completed: int = 0
    best_epoch: int | None = None
    best_metric: float | None = None
    stopped_early: bool = False
    resumed_from: int = 0
    config_hash: str = ""
    out_dir: Path | None = None
    seconds: float = 0.0

    @property
    def epochs_run(self) -> int:
        """Epochs run by this call (``epochs_completed - resumed_from``)."""
        return self.epochs_completed - self.resumed_from

    @property
    def last_checkpoint(self) -> Path | None:
        """``out_dir/last.safetensors`` when there is an output folder."""
        return self.out_dir / LAST if self.out_dir is not None else None

    @property
    def best_checkpoint(self) -> Path | None:
        """``out_dir/best.safetensors`` when there is an output folder."""
        return self.out_dir / BEST if self.out_dir is not None else None


def describe_dataset(dataset: Any) -> dict[str, Any] | None:
    """``dataset.describe()`` when it has one, else its class and length."""
    if dataset is None:
        return None
    describe = getattr(dataset, "describe", None)
    if callable(describe):
        return dict(describe())
    return {"class": type(dataset).__name__, "num_items": len(dataset)}


def _fingerprint(
    model: nn.Module, defense: Any, train_set: Any, val_set: Any, config: TrainConfig
) -> dict[str, Any]:
    meta = model_metadata(model)
    if meta.get("name") is None:
        # Not built through MODELS: identify it by its parameter shapes instead.
        meta["parameter_shapes"] = [list(p.shape) for p in model.state_dict().values()]
    return {
        "model": meta,
        "defense": defense.describe(),
        "dataset": describe_dataset(train_set),
        "val_dataset": describe_dataset(val_set),
        "train_config": config.hashed(),
    }


def _differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        out: list[str] = []
        for key in sorted(set(old) | set(new), key=str):
            where = f"{prefix}.{key}" if prefix else str(key)
            out.extend(_differences(old.get(key), new.get(key), where))
        return out
    return [] if old == new else [f"{prefix}: {old!r} -> {new!r}"]


def _encode_optimizer(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], Any]:
    state = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    encoded: dict[str, Any] = {}
    for index, entry in state["state"].items():
        item: dict[str, Any] = {}
        for key, value in entry.items():
            if isinstance(value, torch.Tensor):
                name = f"optimizer.{index}.{key}"
                tensors[name] = value
                item[key] = {"__tensor__": name}
            else:
                item[key] = value
        encoded[str(index)] = item
    return tensors, {"state": encoded, "param_groups": state["param_groups"]}


def _decode_optimizer(tensors: Mapping[str, torch.Tensor], structure: Any) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for index, entry in structure["state"].items():
        item: dict[str, Any] = {}
        for key, value in entry.items():
            if isinstance(value, dict) and "__tensor__" in value:
                item[key] = tensors[value["__tensor__"]]
            else:
                item[key] = value
        state[int(index)] = item
    return {"state": state, "param_groups": structure["param_groups"]}


def _check_compatible(model: nn.Module, train_set: Any, val_set: Any) -> None:
    model_classes = getattr(model, "num_classes", None)
    for name, dataset in (("train_set", train_set), ("val_set", val_set)):
        if dataset is None:
            continue
        data_classes = getattr(dataset, "num_classes", None)
        if model_classes is not None and data_classes is not None and model_classes != data_classes:
            raise ConfigError(
                f"Expected the model's num_classes ({model_classes}) to match `{name}`'s "
                f"({data_classes})",
                hint="build the model with num_classes=dataset.num_classes",
            )
        if len(dataset) == 0:
            raise ConfigError(f"Expected `{name}` to have items, but it is empty")


def train(
    model: nn.Module,
    defense: Any,
    train_set: Dataset[Any],
    *,
    val_set: Dataset[Any] | None = None,
    config: TrainConfig | None = None,
    out_dir: str | Path | None = None,
    progress: bool | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> TrainResult:
    """Train ``model`` with ``defense``'s objective on ``train_set``.

    Args:
        model: a SegModel; built with :func:`robustseg.engine.build_model`, its checkpoints
            can rebuild it (:func:`robustseg.engine.checkpoint.load_model`).
        defense: a defense (``defense.loss(model, images, labels, sample_ids=...)``), e.g.
            ``DEFENSES.create("hidden-at", lam=1.0)``.
        train_set: the training split (a SegDataset; ``set_epoch`` is called every epoch).
        val_set: the validation split for early stopping and ``best.safetensors``.
        config: the :class:`TrainConfig` (defaults: the paper's settings).
        out_dir: where checkpoints and ``metrics.jsonl`` go; ``None`` writes nothing. An
            existing run there is resumed.
        progress: show a progress bar (only when stderr is a terminal); overrides
            ``config.progress`` when given.
        metadata: extra JSON-serialisable entries for the checkpoints' metadata (not part
            of the configuration hash), e.g. how the CLI built the dataset.

    Returns:
        The :class:`TrainResult`.

    Raises:
        CheckpointError: ``out_dir`` holds a run with another configuration, or a corrupt
            checkpoint (nothing is overwritten).
        ConfigError: a model and dataset that do not fit, or a defense that cannot work with
            the model (e.g. unknown hidden layers), raised before anything is written.
        NumericalError: the loss became NaN or infinite (epoch, step and terms named).
        KeyboardInterrupt: re-raised after an interrupt; the last completed epoch is kept.
    """
    start_time = time.perf_counter()
    config = config if config is not None else TrainConfig()
    if not isinstance(config, TrainConfig):
        raise ConfigError(f"Expected `config` to be a TrainConfig, but got {type(config).__name__}")
    show = config.progress if progress is None else progress
    _check_compatible(model, train_set, val_set)
    defense.check_model(model)
    _dist.init()
    distributed = _dist.is_distributed()
    device = _dist.resolve_device(resolve_device(config.device))
    if distributed:
        show = show and _dist.is_main()
    fingerprint = _fingerprint(model, defense, train_set, val_set, config)
    run_hash = config_hash(fingerprint)
    folder = Path(out_dir) if out_dir is not None else None

    if distributed and device.type == "cuda":
        # Exact batch statistics over the global batch (SyncBatchNorm needs CUDA tensors).
        model = nn.SyncBatchNorm.convert_sync_batchnorm(model)
    model.to(device)
    if config.channels_last:
        model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.SGD(
        model.parameters(),
        lr=config.lr,
        momentum=config.momentum,
        weight_decay=config.weight_decay,
    )
    scaler = torch.amp.GradScaler("cuda", enabled=config.amp and device.type == "cuda")

    history: list[dict[str, Any]] = []
    completed = 0
    global_step = 0
    best_epoch: int | None = None
    best_metric: float | None = None
    bad_epochs = 0
    stopped_early = False
    resumed = None
    if folder is not None:
        root = folder

        def _load() -> dict[str, Any] | None:
            if not (root / LAST).exists():
                return None
            return _resume(root, model, optimizer, scaler, fingerprint, run_hash)

        # Rank 0 reads the checkpoint; its model reaches the others through DDP's initial
        # broadcast, the optimizer and scaler state through this one.
        resumed = _dist.run_on_main(_load)
        if distributed and resumed is not None:
            states = _dist.broadcast_object(
                (optimizer.state_dict(), scaler.state_dict() if scaler.is_enabled() else None)
                if _dist.is_main()
                else None
            )
            if states is not None and not _dist.is_main():
                optimizer.load_state_dict(states[0])
                if states[1] is not None:
                    scaler.load_state_dict(states[1])
    if resumed is not None:
        history = resumed["history"]
        completed = int(resumed["epoch"])
        global_step = int(resumed["global_step"])
        best_epoch = resumed.get("best_epoch")
        best_metric = resumed.get("best_metric")
        bad_epochs = int(resumed.get("bad_epochs", 0))
        stopped_early = bool(resumed.get("stopped_early", False))
        model.to(device)
        logger.info("resuming %s after epoch %d", folder, completed)
    resumed_from = completed
    writes = folder is not None and _dist.is_main()
    if folder is not None and writes:
        make_dirs(folder)
        atomic_write_text(folder / METRICS, "".join(dumps(r) + "\n" for r in history))

    train_len = len(train_set)  # type: ignore[arg-type]
    batch_size = min(config.batch_size, train_len)
    world = _dist.world_size()
    objective: Any = None
    if distributed:
        if batch_size % world:
            raise ConfigError(
                f"Expected `batch_size` ({batch_size}) to be a multiple of the number of "
                f"processes ({world}) for distributed training",
                hint="the batch size is global: each process gets batch_size / WORLD_SIZE",
            )
        objective = torch.nn.parallel.DistributedDataParallel(
            _dist.DistributedObjective(model, defense),
            device_ids=[device.index] if device.type == "cuda" else None,
            # A defense may leave parameters without gradient (e.g. a head it does not use).
            find_unused_parameters=True,
        )
    # Drop the ragged last batch (a batch of 1 breaks BatchNorm and contrastive distances).
    batches = train_len // batch_size
    steps_per_epoch = min(batches, config.steps_per_epoch or batches)
    total_steps = config.epochs * steps_per_epoch

    def _finish() -> TrainResult:
        _dist.barrier()  # rank 0's files exist when train returns on any rank
        return TrainResult(
            model=model,
            history=history,
            epochs_completed=completed,
            best_epoch=best_epoch,
            best_metric=best_metric,
            stopped_early=stopped_early,
            resumed_from=resumed_from,
            config_hash=run_hash,
            out_dir=folder,
            seconds=time.perf_counter() - start_time,
        )

    if stopped_early or completed >= config.epochs:
        return _finish()

    for epoch in range(completed, config.epochs):
        epoch_start = time.perf_counter()
        epoch_seed = derive_seed(config.seed, epoch)
        seed_everything(epoch_seed)
        set_epoch = getattr(train_set, "set_epoch", None)
        if callable(set_epoch):
            set_epoch(epoch)
        loader = make_loader(
            train_set,
            batch_size=batch_size,
            shuffle=True,
            seed=epoch_seed,
            num_workers=config.num_workers,
            drop_last=True,
            pin_memory=device.type == "cuda",
            batch_sampler=_dist.ShardedBatchSampler(
                train_len, batch_size, seed=epoch_seed, rank=_dist.rank(), world=world
            )
            if distributed
            else None,
        )
        sums: dict[str, float] = {}
        steps = 0
        skipped = 0
        model.train()
        try:
            with ProgressBar(
                f"epoch {epoch + 1}/{config.epochs}", steps_per_epoch, enabled=show
            ) as bar:
                for images, masks, index in loader:
                    if steps >= steps_per_epoch:
                        break
                    lr = config.lr * (1.0 - global_step / total_steps) ** config.poly_power
                    for group in optimizer.param_groups:
                        group["lr"] = lr
                    images = images.to(device, non_blocking=True)
                    masks = masks.to(device, non_blocking=True)
                    if config.channels_last:
                        images = images.contiguous(memory_format=torch.channels_last)
                    sample_ids = (index + epoch * train_len).tolist()
                    with autocast(device, config.amp):
                        if objective is not None:
                            loss, logs = objective(images, masks, sample_ids)
                        else:
                            loss, logs = defense.loss(model, images, masks, sample_ids=sample_ids)
                    if distributed:
                        # Global means (and one finite check that agrees on every rank).
                        logs = _dist.all_reduce_mean(logs)
                    if not math.isfinite(float(logs.get("total", float(loss.detach())))):
                        raise NumericalError(
                            f"Training loss is not finite at epoch {epoch + 1}, step {steps + 1}: "
                            f"{format_terms(logs)}",
                            hint="lower the learning rate, or turn off mixed precision",
                        )
                    skipped += scaler_step(scaler, optimizer, loss)
                    global_step += 1
                    steps += 1
                    for key, value in logs.items():
                        sums[key] = sums.get(key, 0.0) + float(value)
                    means = {k: v / steps for k, v in sums.items()}
                    bar.advance(1, means)
                    if steps % config.log_every == 0:
                        logger.info(
                            "epoch %d step %d/%d lr %.3g %s",
                            epoch + 1,
                            steps,
                            steps_per_epoch,
                            lr,
                            format_terms(means),
                        )
        except KeyboardInterrupt:
            if writes and completed:
                logger.warning(
                    "interrupted during epoch %d; the checkpoint of epoch %d in %s is kept and "
                    "a rerun resumes from it",
                    epoch + 1,
                    completed,
                    folder,
                )
            raise
        record: dict[str, Any] = {
            "epoch": epoch + 1,
            "steps": steps,
            "lr": optimizer.param_groups[0]["lr"],
            "train": {k: v / max(steps, 1) for k, v in sums.items()},
            "skipped_steps": skipped,
        }
        if skipped:
            logger.warning(
                "epoch %d: the gradient scaler skipped %d of %d steps (inf/NaN gradients in "
                "float16); loss scale now %g",
                epoch + 1,
                skipped,
                steps,
                scaler.get_scale(),
            )
        improved = True
        # Plain BatchNorm under DDP: give every rank rank 0's running statistics.
        _dist.sync_buffers(model)
        if val_set is not None:
            scores = evaluate(
                model,
                val_set,
                batch_size=config.batch_size,
                device=device,
                progress=False,
                num_workers=config.num_workers,
                amp=config.amp,
            )
            model.train()
            record["val_miou"] = scores.miou
            record["val_pixel_accuracy"] = scores.pixel_accuracy
            metric = scores.miou
            better = math.isfinite(metric) and (
                best_metric is None or metric > best_metric + config.min_delta
            )
            # The first epoch always gives a best checkpoint, even with a NaN metric.
            improved = better or best_epoch is None
            if better:
                best_metric = metric
        if improved:
            best_epoch = epoch + 1
            bad_epochs = 0
        else:
            bad_epochs += 1
        completed = epoch + 1
        if config.patience is not None and val_set is not None and bad_epochs >= config.patience:
            stopped_early = True
        record["seconds"] = time.perf_counter() - epoch_start
        history.append(record)
        logger.info("epoch %d done: %s", completed, dumps(record))
        if folder is not None and writes:
            meta = {
                **dict(metadata or {}),
                **fingerprint,
                "train_config": config.to_dict(),
                "config_hash": run_hash,
                "epoch": completed,
                "global_step": global_step,
                "best_epoch": best_epoch,
                "best_metric": best_metric,
                "metric": "val_miou" if val_set is not None else None,
                "bad_epochs": bad_epochs,
                "stopped_early": stopped_early,
                "history": history,
            }
            if improved:
                save_model(model, folder / BEST, metadata={**meta, "kind": "best"})
            tensors, structure = _encode_optimizer(optimizer)
            # Keep the previous epoch's state until LAST names the new epoch: a kill between
            # the two writes must leave a resumable pair (see _read_state).
            if (folder / STATE).exists():
                os.replace(folder / STATE, folder / PREVIOUS_STATE)
            write_safetensors(
                folder / STATE,
                tensors,
                {
                    "config_hash": run_hash,
                    "epoch": completed,
                    "optimizer": structure,
                    "scaler": scaler.state_dict() if scaler.is_enabled() else None,
                },
            )
            save_model(model, folder / LAST, metadata={**meta, "kind": "last"})
            atomic_write_text(folder / METRICS, "".join(dumps(r) + "\n" for r in history))
        if stopped_early:
            logger.info(
                "early stopping after epoch %d: no val mIoU gain for %d epochs",
                completed,
                bad_epochs,
            )
            break
    return _finish()


def scaler_step(
    scaler: torch.amp.GradScaler, optimizer: torch.optim.Optimizer, loss: torch.Tensor
) -> bool:
    """Backward pass and optimizer step through ``scaler``; whether the step was skipped.

    With mixed precision the scaler skips a step whose gradients hold inf/NaN (float16
    overflow) and lowers its scale; that is detected as a lower scale after ``update()``.
    A disabled scaler never skips.
    """
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    before = scaler.get_scale() if scaler.is_enabled() else 0.0
    scaler.step(optimizer)
    scaler.update()
    return scaler.is_enabled() and scaler.get_scale() < before


def _read_state(folder: Path, epoch: Any) -> tuple[Path, dict[str, torch.Tensor], Any]:
    """The training state of ``epoch``: ``STATE``, or ``PREVIOUS_STATE`` after a kill between
    writing the new state and the new ``LAST``.

    Raises:
        CheckpointError: no state of that epoch, or a corrupt one.
    """
    found = []
    for path in (folder / STATE, folder / PREVIOUS_STATE):
        if not path.exists():
            continue
        tensors, state = read_safetensors(path)
        if state and state.get("epoch") == epoch:
            return path, tensors, state
        found.append(f"'{path}' is of epoch {None if not state else state.get('epoch')}")
    raise CheckpointError(
        f"No training state of epoch {epoch} (the epoch of '{folder / LAST}') in '{folder}': "
        + ("; ".join(found) or f"'{folder / STATE}' does not exist"),
        hint="delete the output folder to start over",
    )


def _resume(
    folder: Path,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    fingerprint: dict[str, Any],
    run_hash: str,
) -> dict[str, Any]:
    last = folder / LAST
    meta = read_metadata(last)
    if meta.get("config_hash") != run_hash:
        old = {key: meta.get(key) for key in fingerprint}
        stored = old.get("train_config")
        if isinstance(stored, Mapping):
            old["train_config"] = {
                k: v for k, v in stored.items() if k in fingerprint["train_config"]
            }
        diffs = _differences(old, fingerprint)
        shown = "; ".join(diffs[:5]) + (f"; and {len(diffs) - 5} more" if len(diffs) > 5 else "")
        raise CheckpointError(
            f"Output folder '{folder}' holds a run with another configuration "
            f"(hash {meta.get('config_hash')} vs {run_hash}): {shown or 'unknown differences'}",
            hint="use another output folder, or delete this one to start over",
        )
    state_path, tensors, state = _read_state(folder, meta.get("epoch"))
    load_state(model, last)
    try:
        optimizer.load_state_dict(_decode_optimizer(tensors, state["optimizer"]))
    except (KeyError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"Training state '{state_path}' is corrupt: {exc}") from None
    if state.get("scaler") and scaler.is_enabled():
        scaler.load_state_dict(state["scaler"])
    return meta
