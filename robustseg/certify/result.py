"""What a certifier returns: :class:`CertifiedResult`, the certified predictions per radius."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import torch

from robustseg.certify.base import ABSTAIN
from robustseg.certify.metrics import CertifiedScores, certified_confusion, certified_scores
from robustseg.errors import ConfigError
from robustseg.metrics import per_image_confusion

__all__ = ["CertifiedResult"]


@dataclass
class CertifiedResult:
    """The certificates of a batch of images, at one or more L2 radii.

    Attributes:
        radii: the radii asked for, in the order given.
        taus: per radius, the class probability ``tau = Phi(radius / sigma)`` each pixel's
            test had to establish.
        predictions: LongTensor ``[R, B, H, W]``: per radius the certified class of each
            pixel, or :data:`ABSTAIN` where its test failed.
        pvalues: float64 ``[R, B, H, W]``: the one-sided binomial p-values of ``p > tau``
            before the multiple-testing correction.
        majority: LongTensor ``[B, H, W]``: the class each pixel's test is about (the mode
            of the ``n0`` selection samples): the smoothed model's plain prediction.
        counts: LongTensor ``[B, H, W]``: how many of the ``n`` estimation samples predict
            ``majority``.
        num_classes: the model's number of classes.
        max_radius: the largest radius any pixel of these images could be certified at
            with this ``n``, ``alpha`` and image size.
        certifier: the certifier's ``describe()``.
        seed: the seed of the noise.
        sample_ids: the images' ids that seeded the noise.
    """

    radii: tuple[float, ...]
    taus: tuple[float, ...]
    predictions: torch.Tensor
    pvalues: torch.Tensor
    majority: torch.Tensor
    counts: torch.Tensor
    num_classes: int
    max_radius: float
    certifier: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    sample_ids: tuple[int, ...] = ()

    @property
    def prediction(self) -> torch.Tensor:
        """``[B, H, W]``: the certified classes (or ``ABSTAIN``) of the one radius.

        Raises:
            ConfigError: the result holds several radii (use :meth:`at` or ``predictions``).
        """
        if len(self.radii) != 1:
            raise ConfigError(
                f"This result holds {len(self.radii)} radii {list(self.radii)}: `prediction` is "
                "that of a single one",
                hint="use result.at(radius).prediction, or result.predictions [R, B, H, W]",
            )
        return self.predictions[0]

    @property
    def certified(self) -> torch.Tensor:
        """Bool ``[R, B, H, W]``: which pixels are certified (do not abstain)."""
        return self.predictions != ABSTAIN

    def at(self, radius: float) -> CertifiedResult:
        """The result of one of its radii only.

        Raises:
            ConfigError: ``radius`` is not one of :attr:`radii`.
        """
        if radius not in self.radii:
            raise ConfigError(
                f"Expected a radius this result was certified at, one of {list(self.radii)}, "
                f"but got {radius!r}"
            )
        index = self.radii.index(radius)
        pick = slice(index, index + 1)
        return replace(
            self,
            radii=(self.radii[index],),
            taus=(self.taus[index],),
            predictions=self.predictions[pick],
            pvalues=self.pvalues[pick],
        )

    def confusion(self, labels: torch.Tensor, ignore_index: int = 255) -> torch.Tensor:
        """Per radius and image, the certified counts ``[R, B, C, C + 1]`` against ``labels``
        (:func:`~robustseg.certify.metrics.certified_confusion`)."""
        return torch.stack(
            [
                certified_confusion(p, labels, self.num_classes, ignore_index)
                for p in self.predictions
            ]
        )

    def smoothed_confusion(self, labels: torch.Tensor, ignore_index: int = 255) -> torch.Tensor:
        """Per image, the plain confusion matrices ``[B, C, C]`` of :attr:`majority`."""
        return per_image_confusion(self.majority, labels, self.num_classes, ignore_index)

    def scores(
        self,
        labels: torch.Tensor,
        *,
        class_names: Sequence[str] | None = None,
        free_class: int | None = None,
        ignore_index: int = 255,
    ) -> list[CertifiedScores]:
        """The certified scores of this batch, one per radius
        (:func:`~robustseg.certify.metrics.certified_scores`).

        For a dataset, sum :meth:`confusion` and :meth:`smoothed_confusion` over its
        batches and call ``certified_scores`` on the sums.
        """
        smoothed = self.smoothed_confusion(labels, ignore_index).sum(dim=0)
        return [
            certified_scores(
                matrix.sum(dim=0),
                radius=radius,
                smoothed=smoothed,
                class_names=class_names,
                free_class=free_class,
            )
            for radius, matrix in zip(self.radii, self.confusion(labels, ignore_index), strict=True)
        ]
