"""``segcertify``: randomized smoothing for segmentation, Fischer, Baader & Vechev 2021.

"Scalable Certified Segmentation via Randomized Smoothing" (ICML 2021), the algorithm of
their ``multiclassify_utils.certify``. Per image and pixel:

1. the class ``c`` is the mode of the model's predictions on ``n0`` noisy copies
   ``x + N(0, sigma^2 I)`` (ties: the lowest class index);
2. among ``n`` further noisy predictions, ``c``'s count ``k`` gives the one-sided binomial
   test of ``p_c > tau``: p-value ``P[X >= k]``, ``X ~ Bin(n, tau)``;
3. the p-values of the image's pixels are corrected for multiple testing at family-wise
   error ``alpha`` (Holm by default, Bonferroni as an option);
4. a pixel whose test is rejected is certified as ``c`` at L2 radius
   ``R = sigma * PhiInv(tau)``, every other pixel abstains.

Each radius asked for gives ``tau = Phi(R / sigma)``; one set of samples serves all of
them. With probability at least ``1 - alpha`` (over the noise) every certified pixel of an
image is the smoothed model's class there for every perturbation of L2 norm <= R.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any, ClassVar

import torch
from torch import nn

from robustseg.attacks.checks import check_sample_ids
from robustseg.certify import stats
from robustseg.certify.base import (
    ABSTAIN,
    CertificationWarning,
    Certifier,
    check_deterministic,
    check_eval_mode,
    check_radii,
)
from robustseg.certify.result import CertifiedResult
from robustseg.certify.sampling import Sampler
from robustseg.defenses.base import SampleIds
from robustseg.engine.microbatch import MicroBatcher, estimate_bytes, parse_memory
from robustseg.errors import ConfigError
from robustseg.models.base import check_images, unchecked_inputs
from robustseg.registry import CERTIFIERS
from robustseg.validation import check_float, check_int, check_positive_float, unknown_choice

__all__ = ["DEFAULT_BATCH_SIZE", "SegCertify"]

#: Noisy samples per forward pass when neither ``batch_size`` nor ``max_memory`` is given.
DEFAULT_BATCH_SIZE = 64


def _check_alpha(alpha: Any) -> float:
    value = check_float("alpha", alpha, low=0.0, high=1.0)
    if not 0.0 < value < 1.0:
        raise ConfigError(
            f"Expected argument `alpha` to be a float in (0, 1), but got {alpha!r}",
            hint="alpha is the family-wise error of an image's certificate, e.g. 0.001",
        )
    return value


@CERTIFIERS.register(
    "segcertify",
    description="SegCertify (Fischer et al. 2021): randomized smoothing per pixel, Holm-corrected.",
)
class SegCertify(Certifier):
    """SegCertify (see the module): per-pixel randomized smoothing with a multiple-testing
    correction over the image's pixels.

    Args:
        sigma: the noise's standard deviation in pixel space [0, 1], > 0; train the model
            with the same (the ``gaussian`` defense).
        n0: selection samples per image, >= 1 (the mode picks each pixel's class).
        n: estimation samples per image, >= 1 (they bound the largest radius, see
            :meth:`max_radius`).
        alpha: the family-wise error per image, in (0, 1).
        correction: ``"holm"`` (default) or ``"bonferroni"``.

    Raises:
        ConfigError: ``sigma <= 0``, ``n0 < 1``, ``n < 1``, ``alpha`` outside (0, 1), naming
            the key.
        UnknownNameError: an unknown ``correction``.

    Example:
        >>> from robustseg import CERTIFIERS
        >>> certifier = CERTIFIERS.create("segcertify", sigma=0.25, n0=10, n=100, alpha=0.001)
        >>> round(certifier.max_radius(pixels=1), 3)  # sigma * PhiInv(alpha ** (1 / n))
        0.375
    """

    name = "segcertify"
    #: Small sample counts for the contract tests (robustseg.testing.contract_certifiers).
    tiny_kwargs: ClassVar[dict[str, Any]] = {"n0": 4, "n": 48, "alpha": 0.01}

    def __init__(
        self,
        *,
        sigma: float = 0.25,
        n0: int = 100,
        n: int = 1000,
        alpha: float = 0.001,
        correction: str = "holm",
    ) -> None:
        self.sigma = check_positive_float("sigma", sigma)
        self.n0 = check_int("n0", n0, minimum=1)
        self.n = check_int("n", n, minimum=1)
        self.alpha = _check_alpha(alpha)
        if correction not in stats.CORRECTIONS:
            raise unknown_choice("correction", str(correction), list(stats.CORRECTIONS))
        self.correction = correction

    def params(self) -> dict[str, Any]:
        """``sigma``, ``n0``, ``n``, ``alpha`` and ``correction``."""
        return {
            "sigma": self.sigma,
            "n0": self.n0,
            "n": self.n,
            "alpha": self.alpha,
            "correction": self.correction,
        }

    def max_radius(self, pixels: int) -> float:
        """The largest radius at which a pixel of a ``pixels``-pixel image can be certified.

        The smallest p-value ``n`` samples can give is ``tau ** n`` (every sample agrees),
        and Holm's and Bonferroni's first threshold is ``alpha / pixels``, so
        ``R <= sigma * PhiInv((alpha / pixels) ** (1 / n))``; ``pixels=1`` gives the bound
        of a single test, ``sigma * PhiInv(alpha ** (1 / n))``. Negative: not even radius 0
        (the majority class) can be certified.
        """
        level = math.exp(math.log(self.alpha / pixels) / self.n)  # in (0, 1)
        return self.sigma * stats.phi_inv(level)

    def _warn_unreachable(self, radii: Sequence[float], height: int, width: int) -> None:
        pixels = height * width
        bound = self.max_radius(pixels)
        for radius in (r for r in radii if r > bound):
            single = self.max_radius(1)
            if bound < 0:
                needed = math.ceil(math.log2(pixels / self.alpha))
                reach = f"no radius, not even 0, can be certified (n >= {needed} can)"
            else:
                reach = f"the largest certifiable radius is {bound:.4g}"
            warnings.warn(
                f"segcertify: radius {radius:g} cannot be certified with n={self.n} samples at "
                f"alpha={self.alpha:g} for {height}x{width} images: {reach} (sigma * PhiInv("
                f"(alpha / pixels) ** (1 / n)); a single pixel's bound sigma * PhiInv(alpha ** "
                f"(1 / n)) is {single:.4g}). Every pixel abstains at radius {radius:g}: raise n "
                "or sigma, or lower the radius",
                CertificationWarning,
                stacklevel=4,
            )

    def certify(
        self,
        model: nn.Module,
        images: torch.Tensor,
        *,
        radius: float | Sequence[float] = 0.0,
        sample_ids: SampleIds = None,
        seed: int = 0,
        batch_size: int | None = None,
        max_memory: int | str | None = None,
    ) -> CertifiedResult:
        """Certify every pixel of ``images`` at each radius (see :class:`Certifier`).

        Raises:
            ConfigError: bad images, radii, ids, seed or batch size, a model in train mode
                or with randomness of its own, or one with more than 255 classes (255 is
                ``ABSTAIN``).
            NumericalError: NaN or infinite logits on a noisy sample.
        """
        check_images(images)
        radii = check_radii(radius)
        if images.shape[0] == 0:
            raise ConfigError("Expected argument `images` to hold at least one image, but got 0")
        ids = check_sample_ids(sample_ids, images.shape[0]) or list(range(images.shape[0]))
        seed = check_int("seed", seed)
        check_eval_mode(model)
        check_deterministic(model, images[:1])
        self._warn_unreachable(radii, images.shape[-2], images.shape[-1])
        with torch.no_grad(), unchecked_inputs(model):
            sampler = self._sampler(model, images, seed, batch_size, max_memory)
            majority, counts = self._sample(sampler, images, ids)
        classes = int(sampler.num_classes or 0)
        if classes > ABSTAIN:
            raise ConfigError(
                f"segcertify labels abstained pixels {ABSTAIN}, but the model predicts {classes} "
                "classes",
                hint=f"certify models of at most {ABSTAIN} classes",
            )
        return self._decide(radii, majority, counts, images, classes, seed, ids)

    def _sampler(
        self,
        model: nn.Module,
        images: torch.Tensor,
        seed: int,
        batch_size: int | None,
        max_memory: int | str | None,
    ) -> Sampler:
        budget = parse_memory(max_memory)
        if batch_size is not None:
            size = check_int("batch_size", batch_size, minimum=1)
        else:
            size = self.n0 + self.n if budget is not None else DEFAULT_BATCH_SIZE
        probed: list[int] = []

        def estimate(start: int, stop: int) -> int:  # off CUDA, once: one sample's bytes
            if not probed:
                with torch.enable_grad():
                    probed.append(estimate_bytes(model, images[:1]))
            return probed[0] * (stop - start)

        batcher = MicroBatcher(budget, images.device, estimate)
        return Sampler(model, sigma=self.sigma, seed=seed, batch_size=size, batcher=batcher)

    def _sample(
        self, sampler: Sampler, images: torch.Tensor, ids: list[int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per image: the mode of the ``n0`` selection samples and its count among ``n``."""
        majority, counts = [], []
        for image, sample_id in zip(images, ids, strict=True):
            selection, estimation = sampler.counts(image, sample_id, (self.n0, self.n))
            mode = selection.argmax(dim=0)  # ties: the lowest class, as numpy's argmax
            majority.append(mode)
            counts.append(estimation.gather(0, mode[None])[0])
        return torch.stack(majority), torch.stack(counts)

    def _decide(
        self,
        radii: tuple[float, ...],
        majority: torch.Tensor,
        counts: torch.Tensor,
        images: torch.Tensor,
        classes: int,
        seed: int,
        ids: list[int],
    ) -> CertifiedResult:
        """The tests and the correction per radius, vectorised over images and pixels."""
        shape = (images.shape[0], *images.shape[-2:])
        predictions, pvalues = [], []
        for radius in radii:
            p = stats.binomial_pvalues(counts, self.n, radius / self.sigma)
            rejected = stats.correct(p, self.alpha, self.correction)
            predictions.append(torch.where(rejected, majority, ABSTAIN).view(shape))
            pvalues.append(p.view(shape))
        return CertifiedResult(
            radii=radii,
            taus=tuple(stats.phi(r / self.sigma) for r in radii),
            predictions=torch.stack(predictions),
            pvalues=torch.stack(pvalues),
            majority=majority.view(shape),
            counts=counts.view(shape),
            num_classes=classes,
            max_radius=self.max_radius(shape[1] * shape[2]),
            certifier=self.describe(),
            seed=seed,
            sample_ids=tuple(ids),
        )
