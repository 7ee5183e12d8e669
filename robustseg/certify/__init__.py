"""Certified segmentation: per-pixel guarantees by randomized smoothing; registry ``CERTIFIERS``.

Every other score robustseg reports is an upper bound (the mIoU that survives the attacks
it knows); a certificate is a lower bound: with probability at least ``1 - alpha`` over the
noise, each certified pixel of an image keeps the smoothed model's class under *every*
perturbation of L2 norm up to the radius. The built-in certifier is ``segcertify``
(Fischer, Baader & Vechev, ICML 2021; :mod:`robustseg.certify.segcertify`); train the
model for it with the ``gaussian`` defense. docs/certify.md explains the method, what
abstaining means and how to choose ``sigma``, ``n0``, ``n`` and ``alpha``.

The package's modules: ``base`` (the :class:`Certifier` contract, :data:`ABSTAIN`),
``sampling`` (the noise, seeded per image and sample), ``stats`` (the binomial test, Holm,
Bonferroni), ``segcertify``, ``result`` (:class:`CertifiedResult`) and ``metrics``
(certified mIoU, abstain rate, certified obstacle-as-free rate, ...).

Example:
    >>> import torch
    >>> from robustseg.certify import ABSTAIN, certify
    >>> from robustseg.engine import build_model
    >>> model = build_model("segformer", variant="tiny", num_classes=2, seed=0).eval()
    >>> images = torch.rand(1, 3, 32, 32)
    >>> result = certify(model, images, sigma=0.25, n0=8, n=64, alpha=0.001, radius=0.0)
    >>> result.prediction.shape, result.prediction.dtype
    (torch.Size([1, 32, 32]), torch.int64)
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from robustseg.certify.base import ABSTAIN, CertificationWarning, Certifier
from robustseg.certify.metrics import CertifiedScores, certified_confusion, certified_scores
from robustseg.certify.result import CertifiedResult
from robustseg.certify.segcertify import SegCertify
from robustseg.defenses.base import SampleIds
from robustseg.registry import CERTIFIERS

__all__ = [
    "ABSTAIN",
    "CERTIFIERS",
    "CertificationWarning",
    "CertifiedResult",
    "CertifiedScores",
    "Certifier",
    "SegCertify",
    "certified_confusion",
    "certified_scores",
    "certify",
]


def certify(
    model: nn.Module,
    images: torch.Tensor,
    *,
    sigma: float,
    n0: int,
    n: int,
    alpha: float,
    radius: float | Sequence[float],
    correction: str = "holm",
    sample_ids: SampleIds = None,
    seed: int = 0,
    batch_size: int | None = None,
    max_memory: int | str | None = None,
) -> CertifiedResult:
    """Certify every pixel of ``images`` with SegCertify (:class:`SegCertify`).

    Args:
        model: the segmentation model, in eval mode and deterministic (images in [0, 1]
            -> logits ``[B, C, H, W]``, ``C <= 255``).
        images: ``[B, 3, H, W]`` in pixel space [0, 1]; the noise is added there.
        sigma: the noise's standard deviation (pixel space), > 0.
        n0: selection samples per image (the mode picks each pixel's class), >= 1.
        n: estimation samples per image (the binomial test), >= 1.
        alpha: the family-wise error of each image's certificate, in (0, 1).
        radius: one L2 radius >= 0 or several; ``tau = Phi(radius / sigma)`` each. Radius 0
            gives the smoothed model's majority class with its guarantee.
        correction: ``"holm"`` or ``"bonferroni"``.
        sample_ids: one id per image seeding its noise (``None``: ``0 .. B - 1``), so a
            certificate does not depend on the batch it was computed in.
        seed: the seed of the noise.
        batch_size: noisy samples per forward pass (default 64, or all ``n0`` / ``n`` at
            once split under ``max_memory`` when a budget is given).
        max_memory: a memory budget (bytes, ``"4GiB"``...) for the forward passes.

    Returns:
        A :class:`CertifiedResult`: ``prediction`` ``[B, H, W]`` (one radius; ``predictions``
        ``[R, B, H, W]`` for several) holds the certified class or :data:`ABSTAIN`, beside
        the per-pixel counts and p-values.

    Raises:
        ConfigError: a bad argument (naming it), a model in train mode or with randomness
            of its own.
        UnknownNameError: an unknown ``correction``.
    """
    certifier = SegCertify(sigma=sigma, n0=n0, n=n, alpha=alpha, correction=correction)
    return certifier(
        model,
        images,
        radius=radius,
        sample_ids=sample_ids,
        seed=seed,
        batch_size=batch_size,
        max_memory=max_memory,
    )
