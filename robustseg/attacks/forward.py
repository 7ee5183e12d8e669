"""Calling the model during an attack: logits extraction, first-forward checks, model guard."""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from robustseg.errors import AttackError, ConfigError
from robustseg.models.base import SegModel


def as_logits(output: Any, x: torch.Tensor) -> torch.Tensor:
    """Dense logits ``[B, C, H, W]`` at the resolution of ``x`` from a model's output.

    Accepts a tensor, an object with ``.logits`` (Hugging Face outputs) or a mapping with
    ``"out"`` / ``"logits"`` (torchvision); lower-resolution logits are upsampled
    bilinearly, as :class:`SegModel` does.

    Raises:
        AttackError: the output is not a 4-d tensor with the batch size of ``x``.
    """
    if not isinstance(output, torch.Tensor):
        if isinstance(output, Mapping):
            output = output.get("out", output.get("logits"))
        else:
            output = getattr(output, "logits", output)
    if not isinstance(output, torch.Tensor) or output.ndim != 4 or output.shape[0] != x.shape[0]:
        shape = list(output.shape) if isinstance(output, torch.Tensor) else type(output).__name__
        raise AttackError(
            f"Expected the model to return logits [B, C, H, W] with B = {x.shape[0]}, "
            f"but got {shape}",
            hint="attacks need dense per-pixel logits; wrap the model in a SegModel",
        )
    if output.shape[-2:] != x.shape[-2:]:
        output = F.interpolate(output, size=x.shape[-2:], mode="bilinear", align_corners=False)
    return output


def _floating_dtype(model: nn.Module) -> torch.dtype | None:
    """The dtype of the model's first floating-point parameter or buffer, if any."""
    for tensor in itertools.chain(model.parameters(), model.buffers()):
        if tensor.is_floating_point():
            return tensor.dtype
    return None


class CheckedForward:
    """``model(x)`` as logits; the first call also validates the output and the labels.

    The checks run once per attack call (they synchronise with the device): NaN or
    constant logits raise :class:`AttackError`, label or target values the model cannot
    predict raise :class:`ConfigError`. An iterate whose dtype differs from the model's
    (float64 images, float32 weights) is cast to the model's dtype for the forward; the
    gradient flows back to the iterate's dtype.

    Args:
        model: the attacked model.
        labels: tensors ``[B, H, W]`` to check against the number of classes, by the name
            used in messages (``labels``, ``target_mask``).
        ignore_index: the label value that is ignored.
    """

    def __init__(
        self, model: nn.Module, labels: Mapping[str, torch.Tensor], *, ignore_index: int
    ) -> None:
        self.model = model
        self.labels = dict(labels)
        self.ignore_index = ignore_index
        self.num_classes: int | None = None
        self.dtype = _floating_dtype(model)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        model_input = x if self.dtype in (None, x.dtype) else x.to(self.dtype)
        logits = as_logits(self.model(model_input), x)
        if self.num_classes is None:
            self._check(logits)
        return logits

    def _check(self, logits: torch.Tensor) -> None:
        lo, hi = (float(v) for v in torch.stack(torch.aminmax(logits.detach())).tolist())
        if lo != lo or hi != hi:
            raise AttackError(
                "model output is NaN",
                hint="check the model's weights (a diverged training run?) and its inputs",
            )
        if lo == hi:
            raise AttackError(
                "model outputs constant logits; gradients are zero",
                hint="an untrained or zero-initialised head cannot be attacked meaningfully",
            )
        num_classes = int(logits.shape[1])
        for name, values in self.labels.items():
            valid = values != self.ignore_index
            bad = values[valid & ((values < 0) | (values >= num_classes))]
            if bad.numel():
                found = torch.unique(bad)[:10].tolist()
                raise ConfigError(
                    f"Expected `{name}` values in [0, {num_classes}) or ignore_index "
                    f"{self.ignore_index}, but found {found}",
                    hint=f"the model predicts {num_classes} classes; check the dataset's "
                    "num_classes and ignore_index",
                )
        self.num_classes = num_classes


@contextmanager
def attack_guard(model: nn.Module) -> Iterator[None]:
    """Prepare ``model`` for an attack and restore it exactly afterwards.

    Parameters that require gradients are frozen (so nothing can write their ``.grad``
    and autograd records no weight-gradient work), and :class:`SegModel` input checks are
    switched off (the attack validated the clean images once and keeps every iterate in
    [0, 1]). The train/eval mode is never touched.
    """
    frozen = [p for p in model.parameters() if p.requires_grad]
    checked = [m for m in model.modules() if isinstance(m, SegModel) and m.check_inputs]
    try:
        for param in frozen:
            param.requires_grad_(False)
        for module in checked:
            module.check_inputs = False
        yield
    finally:
        for param in frozen:
            param.requires_grad_(True)
        for module in checked:
            module.check_inputs = True


def no_valid_pixels(labels: torch.Tensor, ignore_index: int) -> bool:
    """Whether every pixel of ``labels`` is ``ignore_index`` (nothing to attack)."""
    return not bool((labels != ignore_index).any())


__all__ = ["CheckedForward", "as_logits", "attack_guard", "no_valid_pixels"]
