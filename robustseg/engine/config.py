"""The training configuration: :class:`TrainConfig`."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Annotated, Any

from pydantic import ConfigDict
from pydantic.dataclasses import dataclass

from robustseg.errors import ConfigError
from robustseg.validation import (
    check_float,
    check_int,
    check_positive_float,
    check_seed,
    check_str,
    config_errors,
    field_check,
    parse_bool,
    unknown_choice,
)

__all__ = ["OPTIMIZERS", "SCHEDULES", "TrainConfig"]

#: The optimisers :class:`TrainConfig` can name.
OPTIMIZERS = ("sgd", "adamw")
#: The learning-rate schedules :class:`TrainConfig` can name.
SCHEDULES = ("poly", "cosine", "constant")

# Fields that do not change what is learned: left out of the config hash, so a run can be
# resumed on another device, with more workers or another logging interval.
_NOT_HASHED = ("device", "compile", "num_workers", "log_every", "progress")

_Count = Annotated[int, field_check(check_int, minimum=1)]
_Index = Annotated[int, field_check(check_int, minimum=0)]
_Rate = Annotated[float, field_check(check_float, low=0.0)]
_Flag = Annotated[bool, field_check(parse_bool)]


def _check_choice(name: str, value: Any, *, choices: Sequence[str]) -> str:
    """``value`` as one of ``choices`` (an unknown one suggests the closest)."""
    text = check_str(name, value)
    if text not in choices:
        raise unknown_choice(name, text, list(choices))
    return text


def _check_names(name: str, value: Any) -> tuple[str, ...]:
    """``value`` as a tuple of non-empty, distinct strings (one string is a list of one)."""
    items = [value] if isinstance(value, str) else value
    if not isinstance(items, (list, tuple)):
        raise ConfigError(
            f"Expected argument `{name}` to be a list of layer names, but got {value!r}"
        )
    for item in items:
        check_str(f"{name}[]", item)
    if len(set(items)) != len(items):
        raise ConfigError(f"Expected argument `{name}` without repeated names, but got {value!r}")
    return tuple(items)


@config_errors("TrainConfig argument")
@dataclass(frozen=True, config=ConfigDict(extra="forbid", strict=True))
class TrainConfig:
    """How to train (defaults from the paper: SGD, lr 0.01, momentum 0.9, wd 5e-4, batch 16).

    Attributes:
        epochs: number of epochs (an upper bound with early stopping).
        batch_size: images per step.
        optimizer: ``"sgd"`` (with ``momentum``, L2 ``weight_decay``) or ``"adamw"``
            (torch's default betas, decoupled ``weight_decay``; ``momentum`` is unused).
        lr: initial learning rate.
        momentum: SGD momentum.
        weight_decay: weight decay (SGD: L2 added to the gradient; AdamW: decoupled).
        schedule: the learning rate over the ``T = epochs * steps_per_epoch`` optimiser
            steps, updated every step: ``"poly"`` (``lr_t = lr * (1 - t / T) ** poly_power``),
            ``"cosine"`` (``lr_t = lr * (1 + cos(pi * t / T)) / 2``) or ``"constant"``.
        poly_power: the exponent of the poly schedule.
        freeze: parts of the model that are not trained, e.g. ``["encoder.stage1",
            "encoder.stage2"]`` when fine-tuning: layer aliases of the model
            (``model.layer_names()``) or module paths (``named_modules()``). Their
            parameters keep ``requires_grad=False`` and stay out of the optimiser, their
            BatchNorm layers stay in eval mode (running statistics unchanged). An unknown
            name is a ConfigError with the closest names, raised before training.
        patience: early stopping: stop after this many epochs without an improvement of the
            clean validation mIoU by more than ``min_delta``; ``None`` never stops early.
            Needs a validation set.
        min_delta: the smallest mIoU gain that counts as an improvement.
        device: ``"auto"`` (CUDA when available, else CPU), ``"cpu"``, ``"cuda"``,
            ``"cuda:1"``, ...
        amp: mixed precision (float16 with a gradient scaler on CUDA, bfloat16 on CPU).
            The training attack of a defense runs inside the same autocast, so it
            inherits the precision; its iterate and projection stay float32.
        channels_last: use the channels-last memory format (faster convolutions on GPUs).
        compile: compile the model with :func:`torch.compile` (in place, so checkpoints
            keep their keys) for training and validation. A speed option: not part of
            :meth:`hashed`. The first steps are slow while it compiles (on CPU it needs
            a C compiler).
        seed: seeds python, numpy and torch (per epoch: ``seed`` and the epoch number) and
            the data order, so a run is reproducible and a resumed run equals an
            uninterrupted one.
        num_workers: DataLoader worker processes.
        log_every: log the running loss terms every this many steps.
        steps_per_epoch: at most this many steps per epoch (``None``: the whole training
            set); a knob for quick runs and tests.
        progress: show a progress bar (only when stderr is a terminal).

    Every field is checked when the config is made (and by :meth:`replace`): numbers must be
    numbers (``"3"`` is not parsed), booleans are parsed strictly (``True``, ``"false"``,
    ``"yes"``, ``0``; ``"nope"`` is an error), unknown arguments are refused.

    Raises:
        ConfigError: an unknown argument (with the closest known one) or a bad value, e.g.
            "Expected argument `epochs` to be an int >= 1, but got 0".

    Example:
        >>> TrainConfig(epochs=2, amp="false").replace(batch_size=4).to_dict()["batch_size"]
        4
    """

    epochs: _Count = 50
    batch_size: _Count = 16
    optimizer: Annotated[str, field_check(_check_choice, choices=OPTIMIZERS)] = "sgd"
    lr: Annotated[float, field_check(check_positive_float)] = 0.01
    momentum: _Rate = 0.9
    weight_decay: _Rate = 5e-4
    schedule: Annotated[str, field_check(_check_choice, choices=SCHEDULES)] = "poly"
    poly_power: _Rate = 0.9
    freeze: Annotated[tuple[str, ...], field_check(_check_names)] = ()
    patience: Annotated[int | None, field_check(check_int, minimum=1, optional=True)] = 10
    min_delta: _Rate = 0.0
    device: Annotated[str, field_check(check_str)] = "auto"
    amp: _Flag = False
    channels_last: _Flag = False
    compile: _Flag = False
    seed: Annotated[int, field_check(check_seed, minimum=0)] = 0
    num_workers: _Index = 0
    log_every: _Count = 10
    steps_per_epoch: Annotated[int | None, field_check(check_int, minimum=1, optional=True)] = None
    progress: _Flag = True

    def to_dict(self) -> dict[str, Any]:
        """All fields as a dict."""
        return dataclasses.asdict(self)

    def hashed(self) -> dict[str, Any]:
        """The fields that determine the result (all but device, compile, workers, logging)."""
        return {k: v for k, v in self.to_dict().items() if k not in _NOT_HASHED}

    def replace(self, **changes: Any) -> TrainConfig:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)
