"""The :class:`Trainer` behind :func:`robustseg.engine.train`: the steps of one training run.

One method per concern: setting up the model, the optimisation and the batches
(``__init__``), resuming a run folder (:meth:`Trainer._resume`), wrapping the objective for
``DistributedDataParallel`` (:meth:`Trainer._objective`), one epoch
(:meth:`Trainer._train_epoch`), one step with its finite-loss check (:meth:`Trainer._step`),
validation with early stopping (:meth:`Trainer._validate`) and writing the checkpoints
(:meth:`Trainer._write`). :mod:`robustseg.engine.train_api` documents what a run does;
:class:`~robustseg.engine.train_result.TrainResult` is what it returns.
"""

from __future__ import annotations

import logging
import math
import random
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from robustseg._atomic import json_text
from robustseg.engine import distributed as _dist
from robustseg.engine._autocast import autocast
from robustseg.engine._ddp_objective import DistributedObjective
from robustseg.engine._early_stopping import EarlyStopping
from robustseg.engine._fingerprint import fingerprint, run_hash
from robustseg.engine._freezing import Frozen
from robustseg.engine._optimization import Optimization
from robustseg.engine._progress import ProgressBar, format_terms
from robustseg.engine._run_folder import resume, write_epoch, write_metrics
from robustseg.engine.config import TrainConfig
from robustseg.engine.device import resolve_device
from robustseg.engine.evaluation import evaluate
from robustseg.engine.loaders import (
    ShardedBatchSampler,
    check_global_batch,
    count_batches,
    make_loader,
)
from robustseg.engine.train_result import TrainResult
from robustseg.errors import ConfigError, NumericalError
from robustseg.seeding import derive_seed

__all__ = ["TrainResult", "Trainer"]

logger = logging.getLogger(__name__)


@dataclass
class _Totals:
    """Running sums of one epoch's loss terms."""

    sums: dict[str, float] = field(default_factory=dict)
    steps: int = 0
    skipped: int = 0
    lr: float = 0.0

    def add(self, logs: Mapping[str, float], *, skipped: bool, lr: float) -> dict[str, float]:
        """Count one step; the running means of its terms."""
        self.steps += 1
        self.skipped += int(skipped)
        self.lr = lr
        for key, value in logs.items():
            self.sums[key] = self.sums.get(key, 0.0) + float(value)
        return self.means()

    def means(self) -> dict[str, float]:
        """The mean of each term over the steps so far."""
        return {k: v / max(self.steps, 1) for k, v in self.sums.items()}


class Trainer:
    """One training run of ``model`` with ``defense``'s objective (see :func:`train`).

    Build it, then call :meth:`run` once. :func:`~robustseg.engine.train` is
    ``Trainer(model, defense, config or TrainConfig(), train_set, val_set, ...).run()``.

    Args:
        model: the model to train (a SegModel).
        defense: the defense whose ``loss`` is the objective.
        config: the :class:`TrainConfig`.
        train_set: the training split.
        val_set: the validation split (early stopping, ``best.safetensors``) or ``None``.
        out_dir: the run folder (resumed when it holds this run), or ``None``.
        progress: show a progress bar; ``None`` follows ``config.progress``.
        metadata: extra entries for the checkpoints' metadata (not hashed).

    Raises:
        ConfigError: a config that is not a TrainConfig, a model and dataset that do not
            fit, a defense that cannot work with the model or does not train (``as-is``),
            a part to freeze that the model lacks, or a batch size that does not split over
            the processes (before anything is written).
    """

    def __init__(
        self,
        model: nn.Module,
        defense: Any,
        config: TrainConfig,
        train_set: Dataset[Any],
        val_set: Dataset[Any] | None = None,
        *,
        out_dir: str | Path | None = None,
        progress: bool | None = None,
        metadata: Mapping[str, Any] | None = None,
    ) -> None:
        self.start_time = time.perf_counter()
        if not isinstance(config, TrainConfig):
            raise ConfigError(
                f"Expected `config` to be a TrainConfig, but got {type(config).__name__}"
            )
        self.config = config
        _check_trains(defense)
        _check_compatible(model, train_set, val_set)
        defense.check_model(model)
        self.defense, self.train_set, self.val_set = defense, train_set, val_set
        self.metadata = dict(metadata or {})
        _dist.init()
        self.distributed = _dist.is_distributed()
        self.device = resolve_device(self.config.device)
        shown = self.config.progress if progress is None else progress
        self.show = shown and _dist.is_main()
        self.fingerprint = fingerprint(model, defense, train_set, val_set, self.config)
        self.run_hash = run_hash(self.fingerprint)
        self.folder = Path(out_dir) if out_dir is not None else None
        self.writes = self.folder is not None and _dist.is_main()
        self.model = self._place(model)
        self.frozen = Frozen(self.model, self.config.freeze)
        if self.config.freeze:
            self.metadata["frozen"] = self.frozen.record()
        self.train_len = len(train_set)  # type: ignore[arg-type]
        self.batch_size = self._batch_size()
        # Drop the ragged last batch (a batch of 1 breaks BatchNorm and contrastive distances).
        batches = self._batches_per_epoch(train_set)
        self.steps_per_epoch = min(batches, self.config.steps_per_epoch or batches)
        total_steps = self.config.epochs * self.steps_per_epoch
        try:
            self.optimization = Optimization.create(
                self.model, self.config, self.device, total_steps
            )
        except ConfigError:
            self.frozen.release()
            raise
        self.history: list[dict[str, Any]] = []
        self.completed = 0
        self.global_step = 0
        self.resumed_from = 0
        self.stopping = EarlyStopping(self.config.patience, self.config.min_delta)
        self.objective: nn.Module | None = None

    def run(self) -> TrainResult:
        """Resume what ``out_dir`` holds, train the remaining epochs, and say what was done.

        Returns:
            The :class:`TrainResult`.

        Raises:
            CheckpointError: ``out_dir`` holds a run with another configuration, or a
                corrupt checkpoint (nothing is overwritten).
            NumericalError: the loss became NaN or infinite (epoch, step and terms named).
            KeyboardInterrupt: re-raised after an interrupt; the last completed epoch is kept.
        """
        try:
            self._train_epochs()
        finally:
            self.frozen.release()
        return TrainResult(
            model=self.model,
            history=self.history,
            epochs_completed=self.completed,
            best_epoch=self.stopping.best_epoch,
            best_metric=self.stopping.best_metric,
            stopped_early=self.stopping.stopped_early,
            resumed_from=self.resumed_from,
            config_hash=self.run_hash,
            out_dir=self.folder,
            seconds=time.perf_counter() - self.start_time,
        )

    def _train_epochs(self) -> None:
        """Resume, then run the remaining epochs."""
        self._resume()
        if self.folder is not None and self.writes:
            write_metrics(self.folder, self.history)
        # After the resume: DDP's initial broadcast gives every rank rank 0's loaded weights.
        self.objective = self._objective()
        while not self.stopping.stopped_early and self.completed < self.config.epochs:
            self._run_epoch(self.completed)
        _dist.barrier()  # rank 0's files exist when train returns on any rank

    # ------------------------------------------------------------------ setting up
    def _place(self, model: nn.Module) -> nn.Module:
        """The model on the device (SyncBatchNorm in a CUDA group, channels-last and
        ``torch.compile`` if asked)."""
        if self.distributed and self.device.type == "cuda":
            # Exact batch statistics over the global batch (SyncBatchNorm needs CUDA tensors).
            model = nn.SyncBatchNorm.convert_sync_batchnorm(model)
        model.to(self.device)
        if self.config.channels_last:
            model.to(memory_format=torch.channels_last)
        if self.config.compile:
            model.compile()  # in place: state_dict keys (and checkpoints) unchanged
        return model

    def _batches_per_epoch(self, train_set: Dataset[Any]) -> int:
        """Full batches per epoch: fewer than ``len // batch`` when sizes are batched apart."""
        if _dist.is_distributed():
            return self.train_len // self.batch_size
        return count_batches(train_set, batch_size=self.batch_size, shuffle=True, drop_last=True)

    def _batch_size(self) -> int:
        """The global batch size: at most the training set, a multiple of the processes."""
        batch_size = min(self.config.batch_size, self.train_len)
        if self.distributed:
            check_global_batch(batch_size, _dist.world_size())
        return batch_size

    def _objective(self) -> nn.Module | None:
        """The defense's loss inside DistributedDataParallel in a group, else ``None``."""
        if not self.distributed:
            return None
        return torch.nn.parallel.DistributedDataParallel(
            DistributedObjective(self.model, self.defense),
            device_ids=[self.device.index] if self.device.type == "cuda" else None,
            # A defense may leave parameters without gradient (e.g. a head it does not use).
            find_unused_parameters=True,
        )

    def _resume(self) -> None:
        """Continue after the last completed epoch of a run in the output folder, if any.

        Rank 0 reads the checkpoint; its weights reach the other ranks through DDP's initial
        broadcast, the optimisation state through one broadcast here.
        """
        folder = self.folder
        if folder is None:
            return
        meta = _dist.run_on_main(
            lambda: resume(folder, self.model, self.optimization, self.fingerprint, self.run_hash)
        )
        if meta is None:
            return
        if self.distributed:
            state = _dist.broadcast_object(
                self.optimization.state_dict() if _dist.is_main() else None
            )
            if state is not None and not _dist.is_main():
                self.optimization.load_state_dict(state)
        self.history = meta["history"]
        self.completed = self.resumed_from = int(meta["epoch"])
        self.global_step = int(meta["global_step"])
        self.stopping.restore(meta)
        self.model.to(self.device)
        logger.info("resuming %s after epoch %d", folder, self.completed)

    # ------------------------------------------------------------------ one epoch
    def _run_epoch(self, epoch: int) -> None:
        """Train, validate and checkpoint epoch ``epoch`` (0-based)."""
        epoch_start = time.perf_counter()
        record = self._train_epoch(epoch)
        # Plain BatchNorm under DDP: give every rank rank 0's running statistics.
        _dist.sync_buffers(self.model)
        improved = self._validate(record)
        self.completed = epoch + 1
        record["seconds"] = time.perf_counter() - epoch_start
        self.history.append(record)
        logger.info("epoch %d done: %s", self.completed, json_text(record))
        if self.writes:
            self._write(best=improved)
        if self.stopping.stopped_early:
            logger.info(
                "early stopping after epoch %d: no val mIoU gain for %d epochs",
                self.completed,
                self.stopping.bad_epochs,
            )

    def _loader(self, epoch: int) -> DataLoader[Any]:
        """The epoch's batches, seeded from ``(seed, epoch)`` (this rank's shard in a group)."""
        epoch_seed = derive_seed(self.config.seed, epoch)
        seed_everything(epoch_seed)
        set_epoch = getattr(self.train_set, "set_epoch", None)
        if callable(set_epoch):
            set_epoch(epoch)
        shards = ShardedBatchSampler(
            self.train_len,
            self.batch_size,
            seed=epoch_seed,
            rank=_dist.rank(),
            world=_dist.world_size(),
        )
        return make_loader(
            self.train_set,
            batch_size=self.batch_size,
            shuffle=True,
            seed=epoch_seed,
            num_workers=self.config.num_workers,
            drop_last=True,
            pin_memory=self.device.type == "cuda",
            batch_sampler=shards if self.distributed else None,
        )

    def _train_epoch(self, epoch: int) -> dict[str, Any]:
        """The optimiser steps of one epoch; its record (``epoch``, ``steps``, ``train``, ...)."""
        loader = self._loader(epoch)
        totals = _Totals(lr=self.optimization.lr)
        label = f"epoch {epoch + 1}/{self.config.epochs}"
        self.model.train()
        try:
            with ProgressBar(label, self.steps_per_epoch, enabled=self.show) as bar:
                for images, masks, index in loader:
                    if totals.steps >= self.steps_per_epoch:
                        break
                    lr = self.optimization.lr
                    logs, skipped = self._step(images, masks, index, epoch, totals.steps)
                    means = totals.add(logs, skipped=skipped, lr=lr)
                    bar.advance(1, means)
                    if totals.steps % self.config.log_every == 0:
                        logger.info(
                            "epoch %d step %d/%d lr %.3g %s",
                            epoch + 1,
                            totals.steps,
                            self.steps_per_epoch,
                            lr,
                            format_terms(means),
                        )
        except KeyboardInterrupt:
            if self.writes and self.completed:
                logger.warning(
                    "interrupted during epoch %d; the checkpoint of epoch %d in %s is kept and "
                    "a rerun resumes from it",
                    epoch + 1,
                    self.completed,
                    self.folder,
                )
            raise
        if totals.skipped:
            logger.warning(
                "epoch %d: the gradient scaler skipped %d of %d steps (inf/NaN gradients in "
                "float16); loss scale now %g",
                epoch + 1,
                totals.skipped,
                totals.steps,
                self.optimization.scaler.get_scale(),
            )
        return {
            "epoch": epoch + 1,
            "steps": totals.steps,
            "lr": totals.lr,
            "train": totals.means(),
            "skipped_steps": totals.skipped,
        }

    def _step(
        self,
        images: torch.Tensor,
        masks: torch.Tensor,
        index: torch.Tensor,
        epoch: int,
        step: int,
    ) -> tuple[dict[str, float], bool]:
        """One optimiser step; its loss terms and whether the gradient scaler skipped it.

        Raises:
            NumericalError: the loss is NaN or infinite (the same decision on every rank).
        """
        images = images.to(self.device, non_blocking=True)
        masks = masks.to(self.device, non_blocking=True)
        if self.config.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        sample_ids = (index + epoch * self.train_len).tolist()
        with autocast(self.device, self.config.amp):
            if self.objective is not None:
                loss, logs = self.objective(images, masks, sample_ids)
            else:
                loss, logs = self.defense.loss(self.model, images, masks, sample_ids=sample_ids)
        if self.distributed:
            # Global means (and one finite check that agrees on every rank).
            logs = _dist.all_reduce_mean(logs)
        if not math.isfinite(float(logs.get("total", float(loss.detach())))):
            raise NumericalError(
                f"Training loss is not finite at epoch {epoch + 1}, step {step + 1}: "
                f"{format_terms(logs)}",
                hint="lower the learning rate, or turn off mixed precision",
            )
        skipped = self.optimization.step(loss)
        self.global_step += 1
        return logs, skipped

    # ------------------------------------------------------------------ after an epoch
    def _validate(self, record: dict[str, Any]) -> bool:
        """Clean validation mIoU into ``record`` and early stopping; whether it is the best."""
        metric = None
        if self.val_set is not None:
            scores = evaluate(
                self.model,
                self.val_set,
                batch_size=self.config.batch_size,
                device=self.device,
                progress=False,
                num_workers=self.config.num_workers,
                amp=self.config.amp,
            )
            self.model.train()
            record["val_miou"] = scores.miou
            record["val_pixel_accuracy"] = scores.pixel_accuracy
            metric = scores.miou
        return self.stopping.update(record["epoch"], metric)

    def _write(self, *, best: bool) -> None:
        """Write the completed epoch's checkpoints and ``metrics.jsonl`` (rank 0)."""
        if self.folder is None:
            return
        meta = {
            **self.metadata,
            **self.fingerprint,
            "train_config": self.config.to_dict(),
            "config_hash": self.run_hash,
            "epoch": self.completed,
            "global_step": self.global_step,
            **self.stopping.state(),
            "metric": "val_miou" if self.val_set is not None else None,
            "history": self.history,
        }
        write_epoch(self.folder, self.model, self.optimization, meta, best=best)


def seed_everything(seed: int) -> None:
    """Seed python's ``random``, numpy's global RNG and torch (CPU and every CUDA device)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _check_trains(defense: Any) -> None:
    """Refuse a defense that does not train (``as-is``: the model is evaluated as it is)."""
    if not getattr(defense, "trains", True):
        raise ConfigError(
            f"Expected a defense that trains, but '{getattr(defense, 'name', defense)}' does "
            "not: its model is evaluated as it is",
            hint="save the model with robustseg.engine.prepare_as_is(model, out_dir) instead",
        )


def _check_compatible(model: nn.Module, train_set: Any, val_set: Any) -> None:
    """Refuse datasets that are empty or have another number of classes than the model."""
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
