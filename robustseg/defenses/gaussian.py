"""``gaussian``: Gaussian data augmentation, the training that randomized smoothing needs."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from robustseg.defenses.base import Defense, SampleIds
from robustseg.errors import ConfigError
from robustseg.models.base import unchecked_inputs
from robustseg.registry import DEFENSES
from robustseg.seeding import RandomSource, derive_seed
from robustseg.validation import check_float, check_int, check_positive_float

if TYPE_CHECKING:
    from robustseg.attacks.base import Attack

__all__ = ["GaussianAugmentation"]


@DEFENSES.register(
    "gaussian", description="Gaussian data augmentation (Cohen et al. 2019): CE on x + N(0, s^2)."
)
class GaussianAugmentation(Defense):
    """Gaussian data augmentation, Cohen, Rosenfeld & Kolter 2019, "Certified Adversarial
    Robustness via Randomized Smoothing": train on ``x + N(0, sigma^2 I)``.

    ``L = CE(f(x + sigma * eps), y)`` with ``eps ~ N(0, I)`` drawn in pixel space [0, 1],
    not clipped (so training sees the inputs :func:`robustseg.certify.certify` samples; the
    model's input range check is off for that forward pass). A share ``clean_share`` of the
    batch's images, picked at random per image, is left clean. Noise and picks are seeded
    per image from ``derive_seed(seed, sample_id)`` (the engine passes ``epoch * len(dataset)
    + index``), so a training is reproducible and does not depend on the batch order;
    without ``sample_ids`` they come from torch's global generator. One forward pass per
    step; no training attack (an ``attack`` argument is accepted and ignored, as by
    ``none``). Train with the ``sigma`` you certify with.

    Args:
        sigma: the noise's standard deviation in pixel space, > 0 (0.25 is Cohen et al.'s
            middle setting; the certified radius is a multiple of it).
        clean_share: the probability that an image is left clean, in [0, 1) (default 0).
        seed: the seed of the noise.
        attack: ignored.
        ignore_index: label of unlabeled pixels.

    Raises:
        ConfigError: ``sigma <= 0``, ``clean_share`` outside [0, 1) or a bad ``seed``.

    Example:
        >>> from robustseg import DEFENSES
        >>> DEFENSES.create("gaussian", sigma=0.25).describe()["sigma"]
        0.25
    """

    name = "gaussian"
    uses_attack = False

    def __init__(
        self,
        *,
        sigma: float = 0.25,
        clean_share: float = 0.0,
        seed: int = 0,
        attack: Attack | Mapping[str, Any] | str | None = None,
        ignore_index: int = 255,
    ) -> None:
        self.sigma = check_positive_float("sigma", sigma)
        self.clean_share = check_float("clean_share", clean_share, low=0.0, high=1.0)
        if self.clean_share == 1.0:  # no noise at all would be `none`
            raise ConfigError(
                f"Expected argument `clean_share` to be a float in [0, 1), but got {clean_share!r}",
                hint="clean_share 1 trains on clean images only: use the defense 'none'",
            )
        self.seed = check_int("seed", seed)
        super().__init__(attack=attack, ignore_index=ignore_index)

    def params(self) -> dict[str, Any]:
        """``sigma``, ``clean_share``, ``seed`` and ``ignore_index``."""
        return {
            "sigma": self.sigma,
            "clean_share": self.clean_share,
            "seed": self.seed,
            **super().params(),
        }

    def noisy(self, images: torch.Tensor, sample_ids: SampleIds = None) -> torch.Tensor:
        """``images`` plus ``sigma``-scaled Gaussian noise, the clean share left as it is."""
        noise = torch.empty_like(images)
        keep = torch.empty(images.shape[0], device=images.device, dtype=images.dtype)
        if sample_ids is None:
            noise.normal_()
            keep.uniform_()
        else:
            ids = [int(i) for i in sample_ids]
            RandomSource(self.seed, ids, images.device).normal_(noise)
            picks = RandomSource(derive_seed(self.seed, "clean-share"), ids, images.device)
            picks.uniform_(keep.view(-1, 1), 0.0, 1.0)
        noisy = (keep >= self.clean_share).to(images.dtype).view(-1, 1, 1, 1)
        return images + self.sigma * noise * noisy

    def objective(
        self,
        model: nn.Module,
        images: torch.Tensor,
        labels: torch.Tensor,
        adv: torch.Tensor,
        *,
        sample_ids: SampleIds = None,
    ) -> dict[str, torch.Tensor]:
        """``CE(f(x + noise), y)``; logs ``ce_noisy`` and ``total``."""
        with unchecked_inputs(model):
            ce_noisy = self.ce(model(self.noisy(images, sample_ids)), labels)
        return {"ce_noisy": ce_noisy, "total": ce_noisy}
