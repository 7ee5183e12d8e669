"""Uniform random noise in the eps ball: the gradient-free diagnostic when no
``random-search`` attack is registered."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from robustseg.attacks._forward import CheckedForward
from robustseg.attacks.base import Attack
from robustseg.attacks.steps import per_image_score, random_start
from robustseg.seeding import RandomSource
from robustseg.validation import check_int

__all__ = ["UniformNoise"]


class UniformNoise(Attack):
    """Per image, the worst of ``draws`` uniform random points of the eps ball.

    Uses no gradient: a model that only masks its gradients is as weak against it as
    against no masking at all. The worst draw of an image is the one with the largest
    fraction of misclassified pixels (as PGD's restarts choose).

    Args:
        draws: random points tried per image (>= 1).
        **common: ``eps``, ``norm`` and the other arguments of
            :class:`~robustseg.attacks.Attack`.

    Raises:
        ConfigError: an invalid argument, naming it.
    """

    name = "uniform-noise"

    def __init__(self, *, draws: int = 8, **common: Any) -> None:
        super().__init__(**common)
        self.draws = check_int("draws", draws, minimum=1)

    def _parameters(self) -> dict[str, Any]:
        return {"draws": self.draws}

    def _perturb(
        self, forward: CheckedForward, images: Tensor, labels: Tensor, rng: RandomSource
    ) -> Tensor:
        with torch.no_grad():
            best = random_start(images, self.eps, self.norm, rng)
            best_score = self._score(forward, best, labels)
            for _ in range(self.draws - 1):
                adv = random_start(images, self.eps, self.norm, rng)
                score = self._score(forward, adv, labels)
                better = score > best_score
                best[better] = adv[better]
                best_score = torch.where(better, score, best_score)
        return best

    def _score(self, forward: CheckedForward, adv: Tensor, labels: Tensor) -> Tensor:
        return per_image_score(
            forward(adv), labels, ignore_index=self.ignore_index, targeted=self.targeted
        )
