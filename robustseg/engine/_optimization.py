"""How the trainer updates the weights: the optimiser, the learning-rate schedule, the scaler."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.optim.lr_scheduler import CosineAnnealingLR, LRScheduler, PolynomialLR

from robustseg.engine.config import TrainConfig
from robustseg.errors import ConfigError

__all__ = ["ClosedFormCosineLR", "ClosedFormPolynomialLR", "Optimization", "scaler_step"]


class _ClosedForm(LRScheduler):
    """A torch scheduler whose rate is its closed form, a function of the step counter alone.

    The recursive updates of torch's schedulers drift from their closed forms by rounding;
    computing the closed form at every step makes the rate exact, and restoring
    ``state_dict()`` continues the schedule exactly.
    """

    def get_lr(self) -> list[float | torch.Tensor]:
        """The learning rates of the current step, in closed form."""
        return self._get_closed_form_lr()  # type: ignore[attr-defined]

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


class ClosedFormPolynomialLR(_ClosedForm, PolynomialLR):
    """:class:`torch.optim.lr_scheduler.PolynomialLR`, computed in closed form at every step.

    After ``t`` calls of :meth:`step` the learning rate is exactly
    ``base_lr * (1 - min(t, total_iters) / total_iters) ** power`` (torch's own closed form).

    Args:
        optimizer: the optimizer whose ``lr`` is scheduled.
        total_iters: the number of steps over which the rate decays to 0.
        power: the exponent of the decay (0: a constant rate).
    """


class ClosedFormCosineLR(_ClosedForm, CosineAnnealingLR):
    """:class:`torch.optim.lr_scheduler.CosineAnnealingLR`, computed in closed form.

    After ``t`` calls of :meth:`step` the learning rate is exactly
    ``base_lr * (1 + cos(pi * t / T_max)) / 2`` (``eta_min`` 0).

    Args:
        optimizer: the optimizer whose ``lr`` is scheduled.
        T_max: the number of steps over which the rate decays to 0.
    """


def _optimizer(params: list[nn.Parameter], config: TrainConfig) -> torch.optim.Optimizer:
    """``config.optimizer`` over ``params`` with its learning rate and weight decay."""
    if config.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    return torch.optim.SGD(
        params, lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay
    )


def _scheduler(optimizer: torch.optim.Optimizer, config: TrainConfig, total: int) -> _ClosedForm:
    """``config.schedule`` over ``total`` optimiser steps."""
    if config.schedule == "cosine":
        return ClosedFormCosineLR(optimizer, T_max=max(total, 1))
    power = 0.0 if config.schedule == "constant" else config.poly_power
    return ClosedFormPolynomialLR(optimizer, total_iters=total, power=power)


@dataclass
class Optimization:
    """The optimizer, gradient scaler and schedule of a run: what it restores on resume.

    Attributes:
        optimizer: SGD (momentum, weight decay) or AdamW, over the trainable parameters.
        scaler: the gradient scaler (enabled for mixed precision on CUDA only).
        scheduler: the learning rate schedule, stepped once per optimiser step.
    """

    optimizer: torch.optim.Optimizer
    scaler: torch.amp.GradScaler
    scheduler: _ClosedForm

    @classmethod
    def create(
        cls, model: nn.Module, config: TrainConfig, device: torch.device, total_steps: int
    ) -> Optimization:
        """``config``'s optimiser over the trainable parameters, with its schedule.

        Parameters with ``requires_grad=False`` (frozen parts) are left out.

        Args:
            model: the model being trained (on its device).
            config: ``optimizer``, ``lr``, ``momentum``, ``weight_decay``, ``schedule``,
                ``poly_power`` and ``amp``.
            device: the training device (the scaler is enabled on CUDA with ``amp``).
            total_steps: the optimiser steps of the whole run (the schedule's length).

        Returns:
            The optimisation state at step 0.

        Raises:
            ConfigError: every parameter of the model is frozen.
        """
        params = [p for p in model.parameters() if p.requires_grad]
        if not params:
            raise ConfigError(
                "Expected the model to have parameters to train, but all of them are frozen",
                hint="freeze fewer parts (TrainConfig.freeze)",
            )
        optimizer = _optimizer(params, config)
        scaler = torch.amp.GradScaler("cuda", enabled=config.amp and device.type == "cuda")
        return cls(optimizer, scaler, _scheduler(optimizer, config, total_steps))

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
