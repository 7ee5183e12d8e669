"""Early stopping on the clean validation mIoU, and which epoch is the best."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["EarlyStopping"]

# The entries of the state that checkpoints record (and a resumed run restores).
_STATE = ("best_epoch", "best_metric", "bad_epochs", "stopped_early")


@dataclass
class EarlyStopping:
    """The best epoch so far and whether to stop (the trainer's early-stopping state).

    An epoch is the new best when its metric is finite and higher than the best so far by
    more than ``min_delta``; the first epoch is always the best (even with a NaN metric), so
    a run always has a best checkpoint. Without a validation set every epoch is the new best
    and the run never stops early.

    Attributes:
        patience: stop after this many epochs without a new best; ``None`` never stops.
        min_delta: the smallest gain that counts as an improvement.
        best_epoch: the best epoch (1-based) so far, ``None`` before the first.
        best_metric: its metric (``None`` without a validation set).
        bad_epochs: epochs since the best one.
        stopped_early: whether the run should stop.
    """

    patience: int | None
    min_delta: float
    best_epoch: int | None = None
    best_metric: float | None = None
    bad_epochs: int = 0
    stopped_early: bool = False

    def update(self, epoch: int, metric: float | None) -> bool:
        """Take the metric of a completed epoch; whether that epoch is the new best.

        Args:
            epoch: the completed epoch (1-based).
            metric: its validation metric (higher is better), ``None`` without a
                validation set.

        Returns:
            Whether ``epoch`` is now the best epoch.
        """
        improved = True
        if metric is not None:
            better = math.isfinite(metric) and (
                self.best_metric is None or metric > self.best_metric + self.min_delta
            )
            improved = better or self.best_epoch is None
            if better:
                self.best_metric = metric
        if improved:
            self.best_epoch = epoch
            self.bad_epochs = 0
        else:
            self.bad_epochs += 1
        if metric is not None and self.patience is not None and self.bad_epochs >= self.patience:
            self.stopped_early = True
        return improved

    def state(self) -> dict[str, Any]:
        """The state as checkpoints record it: ``best_epoch``, ..., ``stopped_early``."""
        return {key: getattr(self, key) for key in _STATE}

    def restore(self, state: Mapping[str, Any]) -> None:
        """Continue from a checkpoint's :meth:`state`.

        Raises:
            KeyError: an entry of the state is missing.
        """
        for key in _STATE:
            setattr(self, key, state[key])
