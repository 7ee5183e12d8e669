"""Evaluation, clean or under an attack: :func:`evaluate`.

It returns an :class:`~robustseg.engine.eval_result.EvalResult`.

The attack gets the dataset indices as ``sample_ids``, so each image's random start depends
only on the attack's seed and the image, not on the batch it lands in: sharded or
re-batched evaluations give the same adversarial images.

Under ``torch.distributed`` (``torchrun``, see :mod:`robustseg.engine.distributed`) every
rank must call :func:`evaluate`: each rank attacks and scores a contiguous run of the
batches a single process would run, and the per-image confusion matrices are gathered back
into dataset order on every rank, so the result (mIoU, per-image scores) is exactly the
single-process one.

With ``max_memory`` (bytes, or text like ``"4GiB"``) each batch runs as micro-batches sized
to fit that budget (see :mod:`robustseg.engine.microbatch` for how the cost of an image is
measured); with or without it, an out-of-memory error halves the micro-batch and retries.
The attack gets each micro-batch's own ``sample_ids`` and images are scored one by one, so
the result is the one of the unsplit batches.
"""

from __future__ import annotations

import time
import weakref
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, Subset

from robustseg._modes import eval_mode
from robustseg.engine import distributed as _dist
from robustseg.engine._autocast import autocast
from robustseg.engine._progress import ProgressBar
from robustseg.engine.device import resolve_device
from robustseg.engine.eval_result import EvalResult
from robustseg.engine.loaders import eval_shard, make_loader
from robustseg.engine.microbatch import MicroBatcher, estimate_bytes, parse_memory
from robustseg.engine.runtime_scoring import runtime_scorer
from robustseg.errors import AttackError, ConfigError, NumericalError
from robustseg.metrics import per_image_confusion, predicted_labels
from robustseg.validation import check_positive_int

__all__ = ["EvalResult", "evaluate"]


def _span(index: torch.Tensor) -> str:
    ids = index.tolist()
    return f"{ids[0]}..{ids[-1]}" if len(ids) > 1 else str(ids[0])


def _check_finite(logits: torch.Tensor, label: str, index: torch.Tensor, amp: bool) -> None:
    """Raise instead of scoring the argmax of NaN/inf logits (a meaningless mIoU)."""
    finite = torch.isfinite(logits.detach())
    if bool(finite.all()):
        return
    bad = (~finite).flatten(1).any(dim=1)
    images = [int(i) for i, b in zip(index.tolist(), bad.tolist(), strict=True) if b]
    kind = "NaN" if bool(torch.isnan(logits).any()) else "infinite"
    raise NumericalError(
        f"{label}: the model outputs {kind} logits for dataset images {images[:10]}"
        + (f" (and {len(images) - 10} more)" if len(images) > 10 else "")
        + "; its mIoU would be meaningless",
        hint="evaluate without --amp (float16 can overflow)"
        if amp
        else "check the checkpoint's weights (a diverged training run?) and the inputs",
    )


def evaluate(
    model: nn.Module,
    dataset: Dataset[Any],
    *,
    attack: Any = None,
    batch_size: int = 8,
    device: str | torch.device = "auto",
    progress: bool = False,
    num_workers: int = 0,
    amp: bool = False,
    keep_predictions: bool = False,
    description: str | None = None,
    distributed: bool | None = None,
    limit: int | None = None,
    keep_inputs: bool = False,
    max_memory: int | str | None = None,
) -> EvalResult:
    """Evaluate ``model`` on ``dataset``, clean or under ``attack`` (see the module docs).

    Args:
        model: a SegModel, run in eval mode (modes restored after), moved to ``device``.
        dataset: a SegDataset (``num_classes``, ``class_names``, ...); items ``(image, mask)``.
        attack: an attack (``attack(model, images, labels, sample_ids=...)``), or ``None``.
        batch_size: images per batch.
        device: ``"auto"``, ``"cpu"``, ``"cuda"``, ...
        progress: show a progress bar (only on a terminal).
        num_workers: DataLoader workers.
        amp: mixed-precision forward passes (the attack runs inside autocast too).
        keep_predictions: keep the predicted labels in the result.
        description: text for the progress bar.
        distributed: shard over the ranks of the process group; ``None`` (default) does when
            a group of more than one process is initialised, ``False`` never does.
        limit: evaluate only the first ``limit`` items (``None``: all of them).
        keep_inputs: keep the images the model was scored on (adversarial under an attack).
        max_memory: device memory budget per micro-batch, bytes or text (``"500MiB"``).

    Returns:
        The :class:`EvalResult`.

    Raises:
        ConfigError: no classes, no items, a bad batch size, limit or memory budget.
        NumericalError: the model outputs NaN or infinite logits (naming the images).
        AttackError: the attack cannot run meaningfully (NaN or constant logits).
    """
    check_positive_int(batch_size, "batch_size")
    budget = parse_memory(max_memory)
    info = _DataInfo.of(dataset, model)
    sharded = _sharded(distributed)
    dev, loader = _prepare(
        model, _first_items(dataset, limit), device, sharded, batch_size, num_workers
    )
    label = description or ("clean" if attack is None else f"attack {getattr(attack, 'name', '')}")
    run = _Run(model, attack, dev, amp, label, info, keep_predictions, keep_inputs, budget)
    shown = progress and (not sharded or _dist.is_main())
    start = time.perf_counter()
    with eval_mode(model), ProgressBar(label, len(loader), enabled=shown) as bar:
        for images, masks, index in loader:
            run.score(images, masks, index)
            bar.advance(1)
    return run.result(sharded, time.perf_counter() - start)


@dataclass(frozen=True)
class _DataInfo:
    """What scoring needs to know about a dataset's labels."""

    class_names: tuple[str, ...]
    num_classes: int
    ignore_index: int
    free_class: int | None

    @classmethod
    def of(cls, dataset: Dataset[Any], model: nn.Module) -> _DataInfo:
        class_names = tuple(getattr(dataset, "class_names", ()) or ())
        num_classes = getattr(dataset, "num_classes", len(class_names)) or getattr(
            model, "num_classes", 0
        )
        if not num_classes:
            raise ConfigError("Expected a dataset with `num_classes` (a SegDataset)")
        if len(dataset) == 0:  # type: ignore[arg-type]
            raise ConfigError("Expected a non-empty dataset to evaluate, but it has no items")
        return cls(
            class_names=class_names or tuple(str(i) for i in range(num_classes)),
            num_classes=int(num_classes),
            ignore_index=int(getattr(dataset, "ignore_index", 255)),
            free_class=getattr(dataset, "free_class", None),
        )


def _first_items(dataset: Dataset[Any], limit: int | None) -> Dataset[Any]:
    """``dataset`` itself, or its first ``limit`` items (indices unchanged)."""
    if limit is None:
        return dataset
    check_positive_int(limit, "limit")
    length = len(dataset)  # type: ignore[arg-type]
    return dataset if limit >= length else Subset(dataset, range(limit))


def _sharded(distributed: bool | None) -> bool:
    """Whether this evaluation is split over the ranks of a process group."""
    if distributed is None:
        _dist.init()
        distributed = _dist.is_distributed()
    return bool(distributed) and _dist.is_distributed()


def _prepare(
    model: nn.Module,
    dataset: Dataset[Any],
    device: str | torch.device,
    sharded: bool,
    batch_size: int,
    num_workers: int,
) -> tuple[torch.device, DataLoader[Any]]:
    """The device (the model moved there) and the batches in order: all, or this rank's."""
    dev = resolve_device(device)
    model.to(dev)
    loader = make_loader(
        dataset,
        batch_size=batch_size,
        shuffle=False,
        seed=0,
        num_workers=num_workers,
        drop_last=False,
        pin_memory=dev.type == "cuda",
        # Batches of one image size each, also for mixed sizes, contiguous per rank.
        batch_sampler=eval_shard(dataset, batch_size, rank=_dist.rank(), world=_dist.world_size())
        if sharded
        else None,
    )
    return dev, loader


#: Off CUDA, the probe's estimate per model (its architecture does not change between
#: evaluations, e.g. one per eps), so it runs once and not once per evaluation.
_PROBED: weakref.WeakKeyDictionary[nn.Module, dict[tuple[Any, ...], int]] = (
    weakref.WeakKeyDictionary()
)


class _Run:
    """Attacks and scores batches; collects confusion matrices and what is to be kept."""

    def __init__(
        self,
        model: nn.Module,
        attack: Any,
        dev: torch.device,
        amp: bool,
        label: str,
        info: _DataInfo,
        keep_predictions: bool,
        keep_inputs: bool,
        max_memory: int | None = None,
    ) -> None:
        self.model, self.attack, self.dev, self.amp = model, attack, dev, amp
        self.batcher = MicroBatcher(max_memory, dev, self._estimate)
        self._images = torch.empty(0)
        self.label, self.info = label, info
        self.keep_predictions, self.keep_inputs = keep_predictions, keep_inputs
        self.matrices: list[torch.Tensor] = []
        self.scorer = runtime_scorer(model)  # None but for a model with score_with
        self.runtime_matrices: list[torch.Tensor] = []
        self.predictions: list[torch.Tensor] = []
        self.inputs: list[torch.Tensor] = []

    def _attacked(self, images: torch.Tensor, masks: torch.Tensor, index: torch.Tensor) -> Any:
        if self.attack is None:
            return images
        try:
            return self.attack(self.model, images, masks, sample_ids=index.tolist())
        except AttackError as exc:
            raise AttackError(
                f"{self.label}: {exc.message} (dataset images {_span(index)})", hint=exc.hint
            ) from exc

    def _estimate(self, start: int, stop: int) -> int:
        """The probed bytes of images ``start:stop``, once per model, device, amp and size."""
        key = (str(self.dev), self.amp, tuple(self._images.shape[1:]), stop - start)
        known = _PROBED.setdefault(self.model, {})
        if key not in known:
            with autocast(self.dev, self.amp):
                known[key] = estimate_bytes(self.model, self._images[start:stop])
        return known[key]

    def score(self, images: torch.Tensor, masks: torch.Tensor, index: torch.Tensor) -> None:
        """Attack (if any) and score one batch, as micro-batches (see the module docs)."""
        images = images.to(self.dev, non_blocking=True)
        masks = masks.to(self.dev, non_blocking=True)
        self._images = images

        def step(start: int, stop: int) -> None:
            self._score(images[start:stop], masks[start:stop], index[start:stop])

        try:
            self.batcher.run(images.shape[0], images.shape[-2] * images.shape[-1], step)
        finally:
            self._images = torch.empty(0)

    def _score(self, images: torch.Tensor, masks: torch.Tensor, index: torch.Tensor) -> None:
        """Attack (if any) and score one micro-batch; keeps nothing until it is done."""
        with autocast(self.dev, self.amp):
            images = self._attacked(images, masks, index)
            with torch.no_grad():
                logits = self.model(images)
        _check_finite(logits, self.label, index, self.amp)
        pred = predicted_labels(logits)
        info = self.info
        matrix = per_image_confusion(pred, masks, info.num_classes, info.ignore_index)
        self.matrices.append(matrix.cpu())
        if self.scorer is not None:
            self._score_runtime(images, masks, index)
        if self.keep_predictions:
            dtype = torch.uint8 if info.num_classes <= 256 else torch.int64
            self.predictions.append(pred.to("cpu", dtype))
        if self.keep_inputs:
            self.inputs.append(images.detach().to("cpu", torch.float32))

    def _score_runtime(
        self, images: torch.Tensor, masks: torch.Tensor, index: torch.Tensor
    ) -> None:
        """The deployed runtime's per-image confusion of the same (attacked) images."""
        logits = self.scorer(images.detach().float())
        _check_finite(logits, f"{self.label} ({self.scorer.name})", index, False)
        info = self.info
        pred = predicted_labels(logits).to(masks.device)
        self.runtime_matrices.append(
            per_image_confusion(pred, masks, info.num_classes, info.ignore_index).cpu()
        )

    def _runtime_result(self, sharded: bool) -> torch.Tensor | None:
        if self.scorer is None:
            return None
        size = self.info.num_classes
        local = (
            torch.cat(self.runtime_matrices)
            if self.runtime_matrices
            else torch.zeros((0, size, size), dtype=torch.int64)
        )
        return _dist.gather_rows(local.to(self.dev)).cpu() if sharded else local

    def result(self, sharded: bool, seconds: float) -> EvalResult:
        """The result over every image, in dataset order (gathered from every rank)."""
        size = self.info.num_classes
        local = (
            torch.cat(self.matrices)
            if self.matrices
            else torch.zeros((0, size, size), dtype=torch.int64)
        )
        predictions, inputs = self.predictions, self.inputs
        if sharded:
            local = _dist.gather_rows(local.to(self.dev)).cpu()
            predictions = _gather_list(predictions) if self.keep_predictions else []
            inputs = _gather_list(inputs) if self.keep_inputs else []
        attack = self.attack
        result = EvalResult.from_confusion(
            local,
            class_names=self.info.class_names,
            free_class=self.info.free_class,
            attack=attack.describe()
            if attack is not None and hasattr(attack, "describe")
            else None,
            seconds=seconds,
            predictions=_concat(predictions),
            inputs=_concat(inputs),
        )
        result.runtime_per_image_confusion = self._runtime_result(sharded)
        result.scored_with = None if self.scorer is None else str(self.scorer.name)
        return result


def _gather_list(local: list[torch.Tensor]) -> list[torch.Tensor]:
    """Every rank's batches, rank after rank (the shards are contiguous runs of batches)."""
    shards: list[Any] = [None] * _dist.world_size()
    torch.distributed.all_gather_object(shards, local)
    return [batch for shard in shards for batch in shard]


def _concat(batches: list[torch.Tensor]) -> torch.Tensor | None:
    """The batches as one tensor; ``None`` when there are none or their sizes differ."""
    if not batches or len({batch.shape[1:] for batch in batches}) != 1:
        return None
    return torch.cat(batches)
