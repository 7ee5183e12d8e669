"""Projected gradient descent (Madry et al. 2018): ``pgd``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from robustseg.attacks.base import Attack
from robustseg.attacks.forward import CheckedForward
from robustseg.attacks.losses import LOSSES
from robustseg.attacks.steps import iterate, per_image_score, random_start
from robustseg.errors import ConfigError
from robustseg.registry import ATTACKS
from robustseg.seeding import RandomSource
from robustseg.validation import check_bool, check_int, check_positive_float

__all__ = ["PGD", "default_alpha", "resolve_loss"]

#: ``alpha = ALPHA_FACTOR * eps / steps`` unless given (Madry et al.'s 2.5 eps / steps).
ALPHA_FACTOR = 2.5


def default_alpha(eps: float, steps: int, factor: float = ALPHA_FACTOR) -> float:
    """The default step size ``factor * eps / steps``.

    Example:
        >>> default_alpha(0.01, 10)
        0.0025
    """
    return factor * eps / steps


def resolve_loss(loss: Any) -> tuple[Callable[..., Tensor], str]:
    """An attack loss and its name, from a :data:`~robustseg.attacks.losses.LOSSES` name
    or a callable with the loss signature.

    Raises:
        ConfigError: an unknown name (suggesting the closest) or a non-callable.
    """
    if isinstance(loss, str):
        return LOSSES.get(loss), loss
    if callable(loss):
        return loss, getattr(loss, "__qualname__", getattr(loss, "__name__", repr(loss)))
    raise ConfigError(
        f"Expected argument `loss` to be a loss name or a callable, but got {loss!r}",
        hint=f"available losses: {', '.join(LOSSES.list())}",
    )


@ATTACKS.register("pgd", description="PGD (Madry et al. 2018), L-inf or L2, with restarts.")
class PGD(Attack):
    """Projected gradient descent (Madry et al., "Towards Deep Learning Models Resistant
    to Adversarial Attacks", ICLR 2018).

    Norm: L-inf (default) or L2. From a random start in the ball (``random_start``), each
    of ``steps`` iterations ascends the loss, ``x <- proj(x + alpha * sign(grad))`` for
    L-inf and ``x <- proj(x + alpha * grad / ||grad||_2)`` for L2, where ``proj`` projects
    onto the eps ball and clips to [0, 1] (:func:`~robustseg.attacks.steps.iterate`).
    With ``restarts > 1`` it starts again from fresh random points and keeps, per image,
    the result with the largest fraction of misclassified pixels (targeted: of pixels
    predicted as their target). Targeted PGD minimises the loss (CE) to the target.

    Defaults: ``eps = 0.01`` (pixel space), ``steps = 10``,
    ``alpha = 2.5 * eps / steps``, random start on, 1 restart, ``loss = "ce"``.

    Args:
        steps: number of iterations (>= 1).
        alpha: step size (> 0); ``None`` for ``2.5 * eps / steps``.
        random_start: start from a random point of the ball instead of the image.
        restarts: number of random restarts (>= 1), keeping the per-image worst case.
        loss: a :data:`~robustseg.attacks.losses.LOSSES` name (``"ce"``, ``"segpgd"``,
            ``"cospgd"``, ...) or a callable with the loss signature.
        **common: ``eps``, ``norm`` and the other arguments of
            :class:`~robustseg.attacks.Attack`.

    Raises:
        ConfigError: an invalid argument, naming it.

    Example:
        >>> from robustseg import ATTACKS
        >>> attack = ATTACKS.create("pgd", eps=0.01, steps=5)
        >>> attack.describe()["alpha"]
        0.005
    """

    name = "pgd"
    iteration_argument = "steps"
    strength_rank = 4

    def __init__(
        self,
        *,
        steps: int = 10,
        alpha: float | None = None,
        random_start: bool = True,
        restarts: int = 1,
        loss: str | Callable[..., Tensor] = "ce",
        **common: Any,
    ) -> None:
        super().__init__(**common)
        self.steps = check_int("steps", steps, minimum=1)
        self.alpha = (
            self._default_alpha() if alpha is None else check_positive_float("alpha", alpha)
        )
        self.random_start = check_bool("random_start", random_start)
        self.restarts = check_int("restarts", restarts, minimum=1)
        self.loss_fn, self.loss = resolve_loss(loss)

    def _default_alpha(self) -> float:
        return default_alpha(self.eps, self.steps)

    def _parameters(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "alpha": self.alpha,
            "random_start": self.random_start,
            "restarts": self.restarts,
            "loss": self.loss,
        }

    def _run(
        self, forward: CheckedForward, images: Tensor, labels: Tensor, rng: RandomSource
    ) -> Tensor:
        """One run: a start (random or the images) and the steps."""
        adv = (
            random_start(images, self.eps, self.norm, rng) if self.random_start else images.clone()
        )
        return iterate(
            forward,
            self.loss_fn,
            images,
            labels,
            adv,
            eps=self.eps,
            alpha=self.alpha,
            steps=self.steps,
            norm=self.norm,
            ignore_index=self.ignore_index,
            targeted=self.targeted,
        )

    def _perturb(
        self, forward: CheckedForward, images: Tensor, labels: Tensor, rng: RandomSource
    ) -> Tensor:
        best = self._run(forward, images, labels, rng)
        if self.restarts == 1:
            return best
        with torch.no_grad():
            best_score = self._score(forward, best, labels)
        for _ in range(self.restarts - 1):
            adv = self._run(forward, images, labels, rng)
            with torch.no_grad():
                score = self._score(forward, adv, labels)
            better = score > best_score
            best[better] = adv[better]
            best_score = torch.where(better, score, best_score)
        return best

    def _score(self, forward: CheckedForward, adv: Tensor, labels: Tensor) -> Tensor:
        return per_image_score(
            forward(adv), labels, ignore_index=self.ignore_index, targeted=self.targeted
        )
