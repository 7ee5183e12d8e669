"""A defense's training loss as one module, so that DistributedDataParallel can wrap it."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

__all__ = ["DistributedObjective"]


class DistributedObjective(nn.Module):
    """A defense's training loss as a module, so that DDP can wrap the whole objective.

    ``DistributedDataParallel(DistributedObjective(model, defense))`` runs
    ``defense.loss(model, ...)`` inside DDP's forward: the defense calls ``model.forward``,
    ``forward_features`` (forward hooks) and its training attack on the plain model as
    usual, however many forward passes it needs, and DDP prepares one gradient all-reduce
    for the backward of the returned loss. (Calling the plain model outside DDP's forward
    would silently skip the all-reduce; calling the attack through DDP's forward would leave
    a reduction pending, since an attack only takes gradients with respect to the images.)

    Args:
        model: the model being trained (its parameters are this module's).
        defense: the defense (``loss(model, images, labels, sample_ids=...)``).
    """

    def __init__(self, model: nn.Module, defense: Any) -> None:
        super().__init__()
        self.model = model
        self.__dict__["defense"] = defense  # not a submodule, whatever its type

    def forward(
        self,
        images: torch.Tensor,
        labels: torch.Tensor,
        sample_ids: Sequence[int] | None = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """``defense.loss(model, images, labels, sample_ids=sample_ids)``."""
        loss, logs = self.__dict__["defense"].loss(
            self.model, images, labels, sample_ids=sample_ids
        )
        return loss, logs
