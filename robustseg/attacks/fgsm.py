"""The fast gradient sign method (Goodfellow et al. 2015): ``fgsm``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import torch
from torch import Tensor

from robustseg.attacks.base import Attack
from robustseg.attacks.forward import CheckedForward
from robustseg.attacks.pgd import resolve_loss
from robustseg.attacks.steps import loss_arguments, loss_gradient
from robustseg.registry import ATTACKS
from robustseg.seeding import RandomSource

__all__ = ["FGSM"]


@ATTACKS.register("fgsm", description="FGSM (Goodfellow et al. 2015): one L-inf step of size eps.")
class FGSM(Attack):
    """The fast gradient sign method (Goodfellow, Shlens & Szegedy, "Explaining and
    Harnessing Adversarial Examples", ICLR 2015).

    Norm: L-inf. One step of size ``eps`` from the clean image,
    ``x_adv = clip_[0,1](x + eps * sign(grad_x L))``; no random start (so ``seed`` has
    no effect). Targeted FGSM descends the loss (CE) to the target instead.

    Defaults: ``eps = 0.01`` (pixel space), ``loss = "ce"`` (called with
    ``step = steps = 1``).

    Args:
        loss: a :data:`~robustseg.attacks.losses.LOSSES` name or a loss callable.
        **common: ``eps`` (the step size and L-inf radius), ``norm`` (``"linf"`` only)
            and the other arguments of :class:`~robustseg.attacks.Attack`.

    Raises:
        ConfigError: an invalid argument, naming it.
    """

    name = "fgsm"
    default_iterations = 1
    norms: ClassVar[tuple[str, ...]] = ("linf",)

    def __init__(self, *, loss: str | Callable[..., Tensor] = "ce", **common: Any) -> None:
        super().__init__(**common)
        self.loss_fn, self.loss = resolve_loss(loss)

    def _parameters(self) -> dict[str, Any]:
        return {"loss": self.loss}

    def _perturb(
        self, forward: CheckedForward, images: Tensor, labels: Tensor, rng: RandomSource
    ) -> Tensor:
        loss_args = loss_arguments(
            forward,
            self.loss_fn,
            images,
            steps=1,
            ignore_index=self.ignore_index,
            targeted=self.targeted,
        )
        grad = loss_gradient(forward, self.loss_fn, images.clone(), labels, step=1, **loss_args)
        with torch.no_grad():
            # The same arithmetic as torchattacks.FGSM: x + eps * sign(g), then clip.
            return (images + self.eps * grad.sign_()).clamp_(0.0, 1.0)
