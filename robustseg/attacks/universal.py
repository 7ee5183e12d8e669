"""Universal adversarial perturbations for segmentation: ``universal``."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from robustseg._atomic import atomic_write
from robustseg.attacks.fitted import PERTURBATION, FittedAttack
from robustseg.attacks.forward import CheckedForward
from robustseg.attacks.pgd import default_alpha, resolve_loss
from robustseg.attacks.steps import direction_, loss_arguments, loss_gradient, project_
from robustseg.errors import ConfigError
from robustseg.registry import ATTACKS
from robustseg.seeding import RandomSource
from robustseg.validation import check_bool, check_int, check_positive_float

__all__ = ["Universal", "check_size"]


def check_size(size: Any) -> tuple[int, int] | None:
    """``size`` (``None``, an int, or a pair ``(height, width)`` of ints >= 1) as a pair.

    Raises:
        ConfigError: anything else, naming ``size``.

    Example:
        >>> check_size(32), check_size([24, 40]), check_size(None)
        ((32, 32), (24, 40), None)
    """
    if size is None:
        return None
    pair = [size, size] if isinstance(size, int) and not isinstance(size, bool) else size
    if isinstance(pair, (list, tuple)) and len(pair) == 2:
        return check_int("size", pair[0], minimum=1), check_int("size", pair[1], minimum=1)
    raise ConfigError(
        f"Expected argument `size` to be None, an int or a pair (height, width) of ints >= 1, "
        f"but got {size!r}"
    )


def _resized(delta: Tensor, like: Tensor) -> Tensor:
    """``delta [3, h, w]`` as ``[1, 3, H, W]`` at the size of ``like`` (bilinear)."""
    delta = delta.unsqueeze(0)
    if delta.shape[-2:] == like.shape[-2:]:
        return delta
    return F.interpolate(delta, size=like.shape[-2:], mode="bilinear", align_corners=False)


@ATTACKS.register(
    "universal",
    description="Universal perturbation (Metzen et al. 2017): one L-inf or L2 delta for all "
    "images, fitted on training images.",
)
class Universal(FittedAttack):
    """A universal adversarial perturbation (Hendrik Metzen, Chaithanya Kumar, Brox &
    Fischer, "Universal Adversarial Perturbations Against Semantic Image Segmentation",
    ICCV 2017; Moosavi-Dezfooli et al., "Universal adversarial perturbations", CVPR 2017).

    Norm: L-inf (default) or L2. One perturbation ``delta`` with ``||delta|| <= eps`` is
    learnt for all images by projected gradient ascent on training batches: each step
    takes one batch and ascends the batch's loss ``loss(model(clip(x + delta)), y)``,
    ``delta <- proj(delta + alpha * sign(grad))`` (L-inf) or ``alpha * grad /
    ||grad||_2`` (L2), where the gradient sums over the batch's images. Targeted goals
    (``target="obstacle-to-free"``, ``"free-to-obstacle"``) descend the loss to the
    target instead. Fit it with :meth:`fit`, then apply it to any images:
    ``clip(x + delta, 0, 1)``.

    Size: the perturbation is learnt at ``size`` (``None``: the size of the first
    training batch) and resized bilinearly to every image, in training and when applied,
    so it applies to images of any size. Bilinear resizing keeps an L-inf perturbation
    inside its ball; an L2 perturbation resized to more pixels grows, so when applied it
    is projected back onto each image's L2 ball (``eps`` is the L2 radius per image, at
    the image's own size).

    Args:
        steps: optimisation steps of :meth:`fit`, one training batch each (the batches
            are cycled: 10 batches and 50 steps are 5 passes).
        alpha: the step size; default ``2.5 * eps / steps``.
        loss: a :data:`~robustseg.attacks.losses.LOSSES` name or a loss callable.
        size: the perturbation's ``(height, width)`` (or one int), or ``None``.
        random_start: start from a point drawn uniformly in the ball from ``seed``
            (otherwise from zero).
        **common: eps, norm, seed, targeted, target, free_class, ignore_index, amp.

    Raises:
        ConfigError: an invalid argument, naming it.

    Example:
        >>> from robustseg import ATTACKS
        >>> attack = ATTACKS.create("universal", eps=0.03, steps=20)
        >>> attack.describe()["alpha"], attack.is_fitted
        (0.00375, False)
    """

    name = "universal"
    threat_family = "universal"

    def __init__(
        self,
        *,
        steps: int = 100,
        alpha: float | None = None,
        loss: str | Callable[..., Tensor] = "ce",
        size: int | tuple[int, int] | None = None,
        random_start: bool = True,
        **common: Any,
    ) -> None:
        super().__init__(steps=steps, **common)
        self.alpha = (
            default_alpha(self.eps, self.steps)
            if alpha is None
            else check_positive_float("alpha", alpha)
        )
        self.loss_fn, self.loss = resolve_loss(loss)
        self.size = check_size(size)
        self.random_start = check_bool("random_start", random_start)

    def _parameters(self) -> dict[str, Any]:
        size = None if self.size is None else list(self.size)
        return {
            **super()._parameters(),
            "alpha": self.alpha,
            "loss": self.loss,
            "size": size,
            "random_start": self.random_start,
        }

    # ------------------------------------------------------------------ fitting
    def _init_state(self, images: Tensor, rng: RandomSource) -> dict[str, Tensor]:
        height, width = self.size or images.shape[-2:]
        delta = torch.zeros(1, 3, height, width, dtype=images.dtype, device=images.device)
        if self.random_start and self.eps > 0:
            if self.norm == "linf":
                rng.uniform_(delta, -self.eps, self.eps)
            else:
                direction_(rng.normal_(delta), "l2").mul_(rng.uniform_(delta.new_empty(1), 0, 1))
                delta.mul_(self.eps)
        return {PERTURBATION: delta[0]}

    def _fit_step(
        self, forward: CheckedForward, images: Tensor, labels: Tensor, step: int, rng: RandomSource
    ) -> None:
        if self.eps == 0:
            return
        delta = self.require_state("fit")[PERTURBATION]

        def perturbed(d: Tensor) -> Tensor:
            return forward((images + _resized(d, images)).clamp(0.0, 1.0))

        arguments = loss_arguments(
            forward,
            self.loss_fn,
            images,
            steps=self.fit_steps,
            ignore_index=self.ignore_index,
            targeted=self.targeted,
        )
        grad = loss_gradient(
            perturbed, self.loss_fn, delta.detach().clone(), labels, step=step, **arguments
        )
        with torch.no_grad():
            delta = delta + self.alpha * direction_(grad.unsqueeze(0), self.norm)[0]
            self.state = {PERTURBATION: _ball(delta.unsqueeze(0), self.eps, self.norm)[0]}

    # ------------------------------------------------------------------ applying
    def _apply(self, images: Tensor, labels: Tensor, rng: RandomSource) -> Tensor:
        delta = self.require_state("apply")[PERTURBATION].to(images.device, images.dtype)
        adv = images + _resized(delta, images)
        return project_(adv, images, self.eps, self.norm)

    def save_image(self, path: str | os.PathLike[str]) -> Path:
        """Write the perturbation as a PNG, amplified to be visible.

        Grey is zero; the largest magnitude maps to black or white
        (:func:`~robustseg.visualize.amplified_perturbation`).

        Returns:
            ``path``.

        Raises:
            ConfigError: not fitted.
            RobustSegError: the file cannot be written.
        """
        from PIL import Image

        from robustseg.visualize import amplified_perturbation

        delta = self.require_state(f"write {path}")[PERTURBATION].detach().cpu()
        rgb, _ = amplified_perturbation(torch.zeros_like(delta), delta)
        return atomic_write(path, lambda tmp: Image.fromarray(rgb).save(tmp, format="PNG"))


def _ball(delta: Tensor, eps: float, norm: str) -> Tensor:
    """``delta [N, 3, H, W]`` projected onto the ``eps`` ball of ``norm`` (a new tensor)."""
    if norm == "linf":
        return delta.clamp(-eps, eps)
    norms = delta.flatten(1).norm(p=2, dim=1).view(-1, 1, 1, 1)
    return delta * torch.clamp_max(eps / norms, 1.0)
