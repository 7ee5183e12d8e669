"""What :func:`robustseg.engine.train` returns: :class:`TrainResult`."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torch import nn

from robustseg.engine._run_folder import BEST, LAST

__all__ = ["TrainResult"]


@dataclass
class TrainResult:
    """What :func:`~robustseg.engine.train` did.

    Attributes:
        model: the trained model (the state after the last completed epoch; the best
            epoch's weights are in ``best_checkpoint``).
        history: one record per completed epoch (also of earlier, resumed-from calls):
            ``epoch``, ``steps``, ``lr`` (of the epoch's last step), ``seconds``, ``train``
            (mean of each loss term), ``skipped_steps``, and ``val_miou`` /
            ``val_pixel_accuracy`` with a validation set.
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
