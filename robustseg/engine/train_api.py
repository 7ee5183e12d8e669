"""The training API: :func:`train` and :func:`prepare_as_is`, and the run folder they write.

:func:`train` is a thin call of :class:`~robustseg.engine.trainer.Trainer`.

SGD with momentum and weight decay (or AdamW: ``TrainConfig.optimizer``), a learning rate
updated every step (``TrainConfig.schedule``; the default poly schedule is
``lr * (1 - t / T) ** poly_power`` at step ``t`` of the ``T`` steps of the run), optional
frozen parts (``TrainConfig.freeze``: no gradient, not in the optimiser, BatchNorm kept in
eval mode), early stopping on the clean validation mIoU, automatic
device choice, optional mixed precision and channels-last, every RNG seeded, a rich progress
bar with the loss terms, per-epoch metrics in ``out_dir/metrics.jsonl`` and checkpoints in
``out_dir``:

===============================  =====================================================
``last.safetensors``             the model after the last completed epoch (+ ``.json``)
``last.state.safetensors``       optimizer, gradient scaler and schedule of that epoch
``previous.state.safetensors``   the same of the epoch before (so a kill between writing
                                 the state and ``last.safetensors`` can still resume)
``best.safetensors``             the model of the best epoch (+ ``best.json``): highest
                                 clean validation mIoU, or the last epoch without val set
``metrics.jsonl``                one JSON line per completed epoch (``skipped_steps``:
                                 steps the mixed-precision gradient scaler skipped)
===============================  =====================================================

Resume: calling :func:`train` again with the same ``out_dir`` and the same configuration
(model spec and the digest of its initial weights, defense, datasets, train config:
everything but device, workers and logging)
continues after the last completed epoch (weights, optimizer, schedule and early-stopping
state restored); a different configuration raises
:class:`~robustseg.errors.CheckpointError` and nothing is overwritten. Randomness is seeded
per epoch from ``(seed, epoch)`` (python, numpy, torch, the data order, and the attack's
``sample_ids = epoch * len(train_set) + index``), so a resumed run equals an uninterrupted
one. A KeyboardInterrupt mid-epoch leaves the checkpoint of the last completed epoch.

Distributed (``torchrun``, see :mod:`robustseg.engine.distributed`): every rank calls
:func:`train`; the objective runs inside ``DistributedDataParallel`` (gradients averaged over
the ranks), ``config.batch_size`` is the *global* batch (a multiple of ``WORLD_SIZE``) and
each rank takes its slice of every single-process batch
(:class:`~robustseg.engine.loaders.ShardedBatchSampler`) with the same ``sample_ids``, so
the attacks see the same per-image seeds as in one process. BatchNorm becomes SyncBatchNorm
on CUDA; on CPU (gloo) it stays per-rank BatchNorm (statistics of the local batch; rank 0's
running statistics are broadcast). Rank 0 alone resumes, writes checkpoints and
``metrics.jsonl``; its decisions and the optimisation state (optimizer, gradient scaler,
schedule) are broadcast.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torch import nn
from torch.utils.data import Dataset

from robustseg._atomic import make_dirs
from robustseg.engine._fingerprint import initial_weights
from robustseg.engine._run_folder import BEST, LAST, METRICS, PREVIOUS_STATE, STATE
from robustseg.engine.config import TrainConfig
from robustseg.engine.train_result import TrainResult
from robustseg.engine.trainer import Trainer
from robustseg.errors import ConfigError
from robustseg.models.checkpoint import save_model
from robustseg.registry import DEFENSES

__all__ = [
    "BEST",
    "LAST",
    "METRICS",
    "PREVIOUS_STATE",
    "STATE",
    "TrainResult",
    "Trainer",
    "prepare_as_is",
    "train",
]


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
            can rebuild it (:func:`robustseg.models.checkpoint.load_model`).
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

    Example:
        >>> from robustseg import DATASETS, DEFENSES
        >>> from robustseg.engine import TrainConfig, build_model, train
        >>> data = DATASETS.create("synthetic-indoor", split="train", image_size=32, num_items=4)
        >>> model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
        >>> result = train(model, DEFENSES.create("none"), data, config=TrainConfig(epochs=1))
        >>> result.epochs_completed, len(result.history)
        (1, 1)
    """
    trainer = Trainer(
        model,
        defense,
        config if config is not None else TrainConfig(),
        train_set,
        val_set,
        out_dir=out_dir,
        progress=progress,
        metadata=metadata,
    )
    return trainer.run()


def prepare_as_is(
    model: nn.Module, out_dir: str | Path, *, metadata: Mapping[str, Any] | None = None
) -> TrainResult:
    """The ``as-is`` "training": save ``model`` once, unchanged, as the run's best checkpoint.

    A bench row of the ``as-is`` defense is the given model itself; this writes it where a
    training would write its best epoch (``out_dir/best.safetensors`` and ``best.json``), so
    its cells are evaluated and cached like any other. Nothing is trained or validated;
    the metadata records the defense and the digest of the weights (``init``, as a training
    records where it started from).

    Args:
        model: the model to evaluate as it is (built with
            :func:`robustseg.engine.build_model`, it can be rebuilt from the checkpoint).
        out_dir: the run folder (created).
        metadata: extra JSON-serialisable entries for the checkpoint's metadata.

    Returns:
        A :class:`TrainResult` of 0 epochs whose ``best_checkpoint`` is the saved model.

    Raises:
        ConfigError: the model's head was replaced when it was built (its weights have
            another number of classes than the data): that random head is not the model.

    Example:
        >>> import tempfile
        >>> from robustseg.engine import build_model, load_model, prepare_as_is
        >>> model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
        >>> result = prepare_as_is(model, tempfile.mkdtemp())
        >>> again, meta = load_model(result.best_checkpoint)
        >>> result.epochs_completed, meta["defense"]["name"], meta["kind"]
        (0, 'as-is', 'as-is')
    """
    replaced = tuple(getattr(model, "replaced_head", ()))
    if replaced:
        raise ConfigError(
            f"Defense 'as-is' evaluates the given model as it is, but its weights have another "
            f"number of classes than the data's {getattr(model, 'num_classes', '?')}: its head "
            f"({', '.join(replaced)}) would be a random one",
            hint="give the model entry class_map= to map its classes onto the data's, or "
            "fine-tune it with a training defense (none, at, ...)",
        )
    folder = Path(out_dir)
    make_dirs(folder)
    meta = {
        **dict(metadata or {}),
        "defense": DEFENSES.create("as-is").describe(),
        "init": initial_weights(model),
        "epoch": 0,
        "kind": "as-is",
        "history": [],
    }
    save_model(model, folder / BEST, metadata=meta)
    return TrainResult(model=model, epochs_completed=0, out_dir=folder)
