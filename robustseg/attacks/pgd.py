"""Projected gradient descent (Madry et al. 2018): ``pgd``."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any, ClassVar

import torch

from robustseg.attacks._forward import CheckedForward
from robustseg.attacks._seeding import RandomSource
from robustseg.attacks._steps import iterate, per_image_score, random_start
from robustseg.attacks._validation import check_bool, check_int, check_positive_float
from robustseg.attacks.base import Attack
from robustseg.attacks.losses import LOSSES
from robustseg.errors import ConfigError
from robustseg.registry import ATTACKS

__all__ = ["PGD", "PresetLossPGD", "default_alpha", "resolve_loss"]

#: ``alpha = ALPHA_FACTOR * eps / steps`` unless given (Madry et al.'s 2.5 eps / steps).
ALPHA_FACTOR = 2.5


def default_alpha(eps: float, steps: int, factor: float = ALPHA_FACTOR) -> float:
    """The default step size ``factor * eps / steps``.

    Example:
        >>> default_alpha(0.01, 10)
        0.0025
    """
    return factor * eps / steps


def resolve_loss(loss: Any) -> tuple[Callable[..., torch.Tensor], str]:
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
    onto the eps ball and clips to [0, 1]. With ``restarts > 1`` it starts again from
    fresh random points and keeps, per image, the result with the largest fraction of
    misclassified pixels (targeted: of pixels predicted as their target). Targeted PGD
    minimises the loss (CE) to the target.

    Defaults: ``eps = 0.01`` (pixel space), ``steps = 10``,
    ``alpha = 2.5 * eps / steps``, random start on, 1 restart, ``loss = "ce"``.

    Args:
        eps: radius of the ball in pixel space.
        norm: ``"linf"`` or ``"l2"``.
        steps: number of iterations (>= 1).
        alpha: step size (> 0); ``None`` for ``2.5 * eps / steps``.
        random_start: start from a random point of the ball instead of the image.
        restarts: number of random restarts (>= 1), keeping the per-image worst case.
        loss: a :data:`~robustseg.attacks.losses.LOSSES` name (``"ce"``, ``"segpgd"``,
            ``"cospgd"``, ...) or a callable with the loss signature.
        ignore_index: label value of unlabelled pixels.
        seed: seed of the random starts.
        targeted: attack towards a target; implied by ``target``.
        target: a target mask or a named goal (``"obstacle-to-free"``, ...).
        free_class: free-space class index for the named goals.

    Raises:
        ConfigError: an invalid argument, naming it.

    Example:
        >>> from robustseg import ATTACKS
        >>> attack = ATTACKS.create("pgd", eps=0.01, steps=5)
        >>> attack.describe()["alpha"]
        0.005
    """

    name = "pgd"

    def __init__(
        self,
        *,
        eps: float = 0.01,
        norm: str = "linf",
        steps: int = 10,
        alpha: float | None = None,
        random_start: bool = True,
        restarts: int = 1,
        loss: str | Callable[..., torch.Tensor] = "ce",
        ignore_index: int = 255,
        seed: int = 0,
        targeted: bool = False,
        target: str | torch.Tensor | None = None,
        free_class: int = 1,
    ) -> None:
        super().__init__(
            eps=eps,
            norm=norm,
            ignore_index=ignore_index,
            seed=seed,
            targeted=targeted,
            target=target,
            free_class=free_class,
        )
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

    def _perturb(
        self,
        forward: CheckedForward,
        images: torch.Tensor,
        labels: torch.Tensor,
        rng: RandomSource,
    ) -> torch.Tensor:
        best: torch.Tensor | None = None
        best_score: torch.Tensor | None = None
        for _ in range(self.restarts):
            if self.random_start:
                adv = random_start(images, self.eps, self.norm, rng)
            else:
                adv = images.clone()
            adv = iterate(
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
            if self.restarts == 1:
                return adv
            with torch.no_grad():
                score = per_image_score(
                    forward(adv), labels, ignore_index=self.ignore_index, targeted=self.targeted
                )
            if best is None or best_score is None:
                best, best_score = adv, score
                continue
            better = score > best_score
            best[better] = adv[better]
            best_score = torch.where(better, score, best_score)
        if best is None:  # pragma: no cover - restarts >= 1 is validated
            raise ConfigError("Expected argument `restarts` >= 1")
        return best


class PresetLossPGD(PGD):
    """PGD whose loss is fixed by the subclass (``preset_loss``), e.g. SegPGD and CosPGD.

    The subclass's signature is PGD's without ``loss`` (set in ``__init_subclass__``), so the
    registry's argument check, ``robustseg list`` and the CLI see the real parameters.
    """

    preset_loss: ClassVar[str]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        signature = inspect.signature(PGD)
        cls.__signature__ = signature.replace(  # type: ignore[attr-defined]
            parameters=[p for name, p in signature.parameters.items() if name != "loss"]
        )

    def __init__(self, **kwargs: Any) -> None:
        if "loss" in kwargs:
            raise ConfigError(
                f"Attack '{self.name}' has the fixed loss '{self.preset_loss}'; "
                "use pgd with `loss` for another one"
            )
        super().__init__(**kwargs, loss=self.preset_loss)
