"""How the trainer updates the weights: SGD, the poly learning rate and the gradient scaler."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.optim.lr_scheduler import PolynomialLR

from robustseg.engine.config import TrainConfig

__all__ = ["ClosedFormPolynomialLR", "Optimization", "scaler_step"]


class ClosedFormPolynomialLR(PolynomialLR):
    """:class:`torch.optim.lr_scheduler.PolynomialLR`, computed in closed form at every step.

    After ``t`` calls of :meth:`step` the learning rate is exactly
    ``base_lr * (1 - min(t, total_iters) / total_iters) ** power`` (torch's own closed form;
    the recursive update of ``PolynomialLR`` drifts from it by rounding). Because the rate is
    a function of the step counter alone, restoring ``state_dict()`` continues the schedule
    exactly.

    Args:
        optimizer: the optimizer whose ``lr`` is scheduled.
        total_iters: the number of steps over which the rate decays to 0.
        power: the exponent of the decay.
    """

    def get_lr(self) -> list[float | torch.Tensor]:
        """The learning rates of the current step, in closed form."""
        return self._get_closed_form_lr()

    def step(self, epoch: int | None = None) -> None:
        """Advance the schedule by one optimiser step (``epoch`` is not supported).

        A step that the gradient scaler skipped still advances the schedule (the rate is a
        function of the step counter); torch warns about that when it is the first step,
        which is silenced here.

        Raises:
            TypeError: ``epoch`` is given.
        """
        if epoch is not None:
            raise TypeError(f"Expected no `epoch` argument for {type(self).__name__}.step()")
        with warnings.catch_warnings():
            warnings.filterwarnings(
                "ignore",
                message=r"Detected call of `lr_scheduler\.step\(\)` before",
                category=UserWarning,
            )
            super().step()


@dataclass
class Optimization:
    """The optimizer, gradient scaler and schedule of a run: what it restores on resume.

    Attributes:
        optimizer: SGD with momentum and weight decay.
        scaler: the gradient scaler (enabled for mixed precision on CUDA only).
        scheduler: the poly learning rate, stepped once per optimiser step.
    """

    optimizer: torch.optim.Optimizer
    scaler: torch.amp.GradScaler
    scheduler: ClosedFormPolynomialLR

    @classmethod
    def create(
        cls, model: nn.Module, config: TrainConfig, device: torch.device, total_steps: int
    ) -> Optimization:
        """SGD over ``model``'s parameters with ``config``'s settings and poly schedule.

        Args:
            model: the model being trained (on its device).
            config: ``lr``, ``momentum``, ``weight_decay``, ``poly_power`` and ``amp``.
            device: the training device (the scaler is enabled on CUDA with ``amp``).
            total_steps: the optimiser steps of the whole run (the schedule's length).

        Returns:
            The optimisation state at step 0.
        """
        optimizer = torch.optim.SGD(
            model.parameters(),
            lr=config.lr,
            momentum=config.momentum,
            weight_decay=config.weight_decay,
        )
        scaler = torch.amp.GradScaler("cuda", enabled=config.amp and device.type == "cuda")
        scheduler = ClosedFormPolynomialLR(
            optimizer, total_iters=total_steps, power=config.poly_power
        )
        return cls(optimizer, scaler, scheduler)

    @property
    def lr(self) -> float:
        """The learning rate of the next step."""
        return float(self.optimizer.param_groups[0]["lr"])

    def step(self, loss: torch.Tensor) -> bool:
        """Backward, optimiser step and schedule step; whether the scaler skipped the step."""
        skipped = scaler_step(self.scaler, self.optimizer, loss)
        self.scheduler.step()
        return skipped

    def state_dict(self) -> dict[str, Any]:
        """The state of all three (the scaler's is ``None`` when it is disabled)."""
        return {
            "optimizer": self.optimizer.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else None,
            "scheduler": self.scheduler.state_dict(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict` (a scaler state is ignored when the scaler is off)."""
        self.optimizer.load_state_dict(state["optimizer"])
        if state.get("scaler") and self.scaler.is_enabled():
            self.scaler.load_state_dict(state["scaler"])
        self.scheduler.load_state_dict(state["scheduler"])


def scaler_step(
    scaler: torch.amp.GradScaler, optimizer: torch.optim.Optimizer, loss: torch.Tensor
) -> bool:
    """Backward pass and optimizer step through ``scaler``; whether the step was skipped.

    With mixed precision the scaler skips a step whose gradients hold inf/NaN (float16
    overflow) and lowers its scale; that is detected as a lower scale after ``update()``.
    A disabled scaler never skips.

    Args:
        scaler: the gradient scaler (enabled or not).
        optimizer: the optimizer to step.
        loss: the loss to differentiate.

    Returns:
        Whether the scaler skipped the optimizer step.
    """
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    before = scaler.get_scale() if scaler.is_enabled() else 0.0
    scaler.step(optimizer)
    scaler.update()
    return scaler.is_enabled() and scaler.get_scale() < before
