"""The attack-loss contract, checked for every selected entry of ``LOSSES``.

A loss is called as ``loss(logits, labels, *, step, steps, ignore_index, targeted)`` (and
``clean_logits=`` when it declares that parameter): it returns a finite scalar that
ignored pixels do not change, differentiable in the logits; ``targeted=True`` negates it;
a loss that declares ``reduction`` returns with ``reduction="none"`` the per-pixel values
``[B, H, W]``, zero at ignored pixels, whose mean over the valid pixels is the scalar.
``pgd`` runs with it by name and stays in its eps ball.
"""

from __future__ import annotations

import inspect
from typing import Any

import pytest
import torch

from robustseg import ATTACKS
from robustseg.registry import LOSSES
from robustseg.testing.expect import expect
from robustseg.testing.selection import contract_names
from robustseg.testing.tiny import make_batch, make_tiny

__all__ = [
    "LOSS_NAMES",
    "call_loss",
    "test_loss_drives_pgd",
    "test_loss_ignores_ignored_pixels",
    "test_loss_is_a_differentiable_scalar",
    "test_loss_per_pixel_reduction",
    "test_loss_targeted_negates",
]

LOSS_NAMES = contract_names("attack_losses")


def _inputs(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    logits = torch.randn(2, 4, 6, 7, generator=gen)
    clean = torch.randn(2, 4, 6, 7, generator=gen)
    labels = torch.randint(0, 4, (2, 6, 7), generator=gen)
    labels[0, 0] = 255
    return logits, clean, labels


def _declares(loss: Any, parameter: str) -> bool:
    try:
        return parameter in inspect.signature(loss).parameters
    except (TypeError, ValueError):
        return False


def call_loss(
    name: str,
    logits: torch.Tensor,
    labels: torch.Tensor,
    clean: torch.Tensor,
    *,
    targeted: bool = False,
    **extra: Any,
) -> torch.Tensor:
    """Call the loss ``name`` as the step loop does (``clean_logits`` if it declares it)."""
    loss = LOSSES.get(name)
    if _declares(loss, "clean_logits"):
        extra["clean_logits"] = clean
    return loss(logits, labels, step=1, steps=2, ignore_index=255, targeted=targeted, **extra)


@pytest.mark.parametrize("name", LOSS_NAMES)
def test_loss_is_a_differentiable_scalar(name: str) -> None:
    logits, clean, labels = _inputs()
    logits.requires_grad_(True)
    value = call_loss(name, logits, labels, clean)
    expect(value.ndim == 0, f"'{name}' returned shape {tuple(value.shape)}, not a scalar")
    expect(bool(torch.isfinite(value)), f"'{name}' returned {float(value.detach())}")
    (grad,) = torch.autograd.grad(value, logits)
    expect(float(grad.abs().sum()) > 0, f"'{name}' gives no gradient to the logits")


@pytest.mark.parametrize("name", LOSS_NAMES)
def test_loss_targeted_negates(name: str) -> None:
    logits, clean, labels = _inputs(1)
    plain = float(call_loss(name, logits, labels, clean))
    targeted = float(call_loss(name, logits, labels, clean, targeted=True))
    # Negated, or (a loss weighting pixels by the goal, as SegPGD) of the opposite sign.
    negated = targeted == pytest.approx(-plain, rel=1e-5, abs=1e-7)
    expect(
        negated or targeted <= 0 <= plain,
        f"'{name}' targeted {targeted} is not negated (untargeted {plain})",
    )


@pytest.mark.parametrize("name", LOSS_NAMES)
def test_loss_ignores_ignored_pixels(name: str) -> None:
    logits, clean, labels = _inputs(2)
    value = float(call_loss(name, logits, labels, clean))
    changed = logits.clone()
    changed[0, :, 0] = 50.0  # the ignored row of image 0
    again = float(call_loss(name, changed, labels, clean))
    expect(
        again == pytest.approx(value, rel=1e-5, abs=1e-7),
        f"'{name}' changes ({value} -> {again}) with the logits of ignored pixels",
    )


@pytest.mark.parametrize("name", LOSS_NAMES)
def test_loss_per_pixel_reduction(name: str) -> None:
    if not _declares(LOSSES.get(name), "reduction"):
        pytest.skip(f"'{name}' declares no reduction (APGD calls it per image)")
    logits, clean, labels = _inputs(3)
    scalar = call_loss(name, logits, labels, clean)
    pixels = call_loss(name, logits, labels, clean, reduction="none")
    expect(pixels.shape == labels.shape, f"'{name}' per-pixel shape {tuple(pixels.shape)}")
    expect(bool((pixels[labels == 255] == 0).all()), f"'{name}' is not zero at ignored pixels")
    valid = int((labels != 255).sum())
    expect(
        float(pixels.sum() / valid) == pytest.approx(float(scalar), rel=1e-5, abs=1e-7),
        f"'{name}': the per-pixel values do not average to the scalar",
    )


@pytest.mark.parametrize("name", LOSS_NAMES)
def test_loss_drives_pgd(name: str) -> None:
    images, labels = make_batch(2, seed=4)
    attack = ATTACKS.create("pgd", loss=name, eps=0.03, steps=2, seed=0)
    adv = attack(make_tiny(), images, labels)
    expect(
        float((adv - images).abs().max()) <= 0.03 + 1e-6,
        f"pgd with loss '{name}' left the eps ball",
    )
    expect(float((adv - images).abs().max()) > 0, f"pgd with loss '{name}' moved no pixel")
