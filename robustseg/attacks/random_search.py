"""``random-search``: a gradient-free L-inf attack, for the gradient-masking check.

A defense that masks gradients (a non-differentiable input layer, shattered or noisy
gradients) defeats gradient attacks without being robust; an attack that never looks at
a gradient is not fooled that way. If random search does better than the white-box
attacks, the white-box numbers are not to be trusted (Athalye et al., "Obfuscated
Gradients Give a False Sense of Security", ICML 2018).

The scheme follows Square Attack's L-inf random search (Andriushchenko et al., "Square
Attack: a query-efficient black-box adversarial attack via random search", ECCV 2020),
with robustseg's per-image worst-case criterion instead of a classification margin:

1. start from vertical stripes: each column of each colour channel gets ``+eps`` or
   ``-eps`` at random (a vertex of the eps ball), clipped to [0, 1];
2. each of ``queries`` iterations proposes, per image, a copy of its current best
   perturbation in which one random square window gets a new random ``+-eps`` per
   channel; the square covers a fraction ``p`` of the image, ``p`` starting at
   ``p_init`` and halving at Square Attack's schedule (its iterations 10, 50, 200, 500,
   1000, 2000, 4000, 6000 and 8000 of 10 000, scaled to ``queries``);
3. a proposal replaces the image's best when it misclassifies a larger fraction of the
   valid pixels (:func:`~robustseg.attacks.steps.per_image_score`, the bench's
   worst-case criterion), or the same fraction with a larger mean cross-entropy (the
   tie-break that lets the search move across plateaus of the pixel count). Targeted:
   the fraction of pixels predicted as their target, and a smaller cross-entropy to it.

It runs under ``torch.no_grad()`` (one forward per query and one for the start, no
backward at all) and an image whose valid pixels are all fooled keeps that result (the search stops
when every image is there).
Random numbers come from the attack's :class:`~robustseg.seeding.RandomSource`, so with
``sample_ids`` an image's search does not depend on its batch-mates.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor

from robustseg.attacks.base import Attack
from robustseg.attacks.forward import CheckedForward
from robustseg.attacks.steps import per_image_score
from robustseg.registry import ATTACKS
from robustseg.seeding import RandomSource
from robustseg.validation import check_float, check_int

__all__ = ["RandomSearch", "square_fraction"]

# Square Attack's checkpoints (of 10 000 iterations) where the square's area halves.
_HALVINGS = (10, 50, 200, 500, 1000, 2000, 4000, 6000, 8000)


def square_fraction(p_init: float, query: int, queries: int) -> float:
    """The fraction of the image the square covers at ``query`` (0-based) of ``queries``.

    Args:
        p_init: the fraction at the start.
        query: the iteration.
        queries: the number of iterations.

    Returns:
        ``p_init`` halved once per checkpoint of Square Attack's schedule passed.

    Example:
        >>> square_fraction(0.1, 0, 100), square_fraction(0.1, 99, 100)
        (0.1, 0.0001953125)
    """
    scaled = int(query / queries * 10_000)
    return p_init / 2 ** sum(scaled > point for point in _HALVINGS)


class RandomSearch(Attack):
    """Gradient-free L-inf random search with square updates (see the module docstring).

    Defaults: ``eps = 0.01``, ``queries = 100``, ``p_init = 0.1``.

    Args:
        queries: the number of proposals per image (>= 1); each costs one forward of
            the batch.
        p_init: the fraction of the image the first squares cover, in (0, 1].
        **common: ``eps`` and the other arguments of :class:`~robustseg.attacks.Attack`
            (L-inf only).

    Raises:
        ConfigError: an invalid argument, naming it.

    Example:
        >>> from robustseg import ATTACKS
        >>> attack = ATTACKS.create("random-search", eps=0.01, queries=50)
        >>> attack.describe()["queries"], attack.norm
        (50, 'linf')
    """

    name = "random-search"
    iteration_argument = "queries"
    gradient_free = True
    norms: ClassVar[tuple[str, ...]] = ("linf",)

    def __init__(self, *, queries: int = 100, p_init: float = 0.1, **common: Any) -> None:
        super().__init__(**common)
        self.queries = check_int("queries", queries, minimum=1)
        self.p_init = check_float("p_init", p_init, low=1e-6, high=1.0)

    def _parameters(self) -> dict[str, Any]:
        return {"queries": self.queries, "p_init": self.p_init}

    def _evaluate(self, forward: CheckedForward, adv: Tensor, labels: Tensor) -> Tensor:
        """``[B, 2]``: the per-image score and the tie-break (mean CE, signed)."""
        logits = forward(adv)
        score = per_image_score(
            logits, labels, ignore_index=self.ignore_index, targeted=self.targeted
        )
        valid = labels != self.ignore_index
        safe = labels.masked_fill(~valid, 0)
        ce = F.cross_entropy(logits.float(), safe, reduction="none") * valid
        mean_ce = ce.sum(dim=(1, 2)) / valid.sum(dim=(1, 2)).clamp(min=1)
        return torch.stack([score, -mean_ce if self.targeted else mean_ce], dim=1)

    def _start(self, images: Tensor, rng: RandomSource) -> Tensor:
        """Vertical stripes of ``+-eps`` per channel and column."""
        batch, channels, _, width = images.shape
        signs = rng.uniform_(images.new_empty(batch, channels, 1, width), 0.0, 1.0)
        return torch.where(signs < 0.5, -self.eps, self.eps).expand_as(images).clone()

    def _propose(self, delta: Tensor, query: int, rng: RandomSource) -> Tensor:
        """``delta`` with one random square per image set to new ``+-eps`` per channel."""
        batch, channels, height, width = delta.shape
        fraction = square_fraction(self.p_init, query, self.queries)
        side = max(1, min(height, width, round((fraction * height * width) ** 0.5)))
        draws = rng.uniform_(delta.new_empty(batch, 2 + channels), 0.0, 1.0)
        top = (draws[:, 0] * (height - side + 1)).long().view(batch, 1, 1, 1)
        left = (draws[:, 1] * (width - side + 1)).long().view(batch, 1, 1, 1)
        rows = torch.arange(height, device=delta.device).view(1, 1, height, 1)
        cols = torch.arange(width, device=delta.device).view(1, 1, 1, width)
        window = (rows >= top) & (rows < top + side) & (cols >= left) & (cols < left + side)
        signs = torch.where(draws[:, 2:] < 0.5, -self.eps, self.eps).view(batch, channels, 1, 1)
        return torch.where(window, signs.to(delta.dtype), delta)

    def _perturb(
        self, forward: CheckedForward, images: Tensor, labels: Tensor, rng: RandomSource
    ) -> Tensor:
        with torch.no_grad():
            delta = self._start(images, rng)
            best = (images + delta).clamp_(0.0, 1.0)
            best_value = self._evaluate(forward, best, labels)
            for query in range(self.queries):
                if bool((best_value[:, 0] >= 1.0).all()):
                    break
                proposal = self._propose(delta, query, rng)
                adv = (images + proposal).clamp_(0.0, 1.0)
                value = self._evaluate(forward, adv, labels)
                better = (value[:, 0] > best_value[:, 0]) | (
                    (value[:, 0] == best_value[:, 0]) & (value[:, 1] > best_value[:, 1])
                )
                better &= best_value[:, 0] < 1.0  # a fully fooled image is final
                keep = better.view(-1, 1, 1, 1)
                delta = torch.where(keep, proposal, delta)
                best = torch.where(keep, adv, best)
                best_value = torch.where(better.view(-1, 1), value, best_value)
        return best


ATTACKS.register(
    "random-search",
    description="Gradient-free L-inf random search with square updates (Square Attack's "
    "scheme, per-image worst-case criterion), for the gradient-masking check.",
    obj=RandomSearch,
)
