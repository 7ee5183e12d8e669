"""The corruption contract: :class:`Corruption`.

A corruption is called on a batch at a severity::

    out = corrupt(images, severity, seed=0, sample_ids=None)   # images [B,3,H,W] in [0, 1]

It returns corrupted images of the same shape, dtype and device, in [0, 1]. The randomness
(noise, drop positions, the blur direction ...) comes from the seed: with ``sample_ids`` image
``i`` draws from ``derive_seed(seed, sample_ids[i])``, so its corruption does not depend on its
batch-mates or the batch order (as an attack's random start); without them image ``i`` of the
batch uses ``derive_seed(seed, i)``. Each image is corrupted on its own (a batch of one), so
its result is the same bits whatever its batch: batched float kernels (the DCT of a JPEG
codec, a convolution) round differently at different batch sizes on some processors.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, ClassVar

import torch
from torch import Tensor

from robustseg.attacks.checks import check_sample_ids
from robustseg.errors import ConfigError
from robustseg.models.base import check_images
from robustseg.seeding import derive_seed
from robustseg.validation import check_int

__all__ = ["SEVERITIES", "Corruption", "check_severity"]

#: The severities every corruption accepts.
SEVERITIES = (1, 2, 3, 4, 5)


def check_severity(severity: Any) -> int:
    """``severity`` as an int in 1..5.

    Raises:
        ConfigError: not an int, or outside 1..5, naming the value.
    """
    if isinstance(severity, bool) or not isinstance(severity, int):
        raise ConfigError(
            f"Expected argument `severity` to be an int in 1..5, but got {severity!r}"
        )
    if severity not in SEVERITIES:
        raise ConfigError(f"Expected argument `severity` to be an int in 1..5, but got {severity}")
    return severity


class Corruption(ABC):
    """Base class of robustseg's corruptions (pixel space [0, 1], severities 1-5).

    Subclasses implement :meth:`_corrupt`; :meth:`__call__` checks the arguments, derives one
    seed per image, calls :meth:`_corrupt` on each image alone and checks the result.

    Attributes:
        name: the registry name.
        family: ``"common"`` (the -C benchmarks' 15) or ``"robot"``.
    """

    name: ClassVar[str] = "corruption"
    family: ClassVar[str] = "robot"

    @abstractmethod
    def _corrupt(self, images: Tensor, severity: int, seeds: list[int]) -> Tensor:
        """The corrupted images (any float dtype, in [0, 1]); ``seeds`` has one int per image.

        :meth:`__call__` passes one image at a time (``[1, 3, H, W]`` with one seed); the
        batch dimension stays so that batched implementations work unchanged.
        """

    def __call__(
        self,
        images: Tensor,
        severity: int,
        *,
        seed: int = 0,
        sample_ids: Sequence[int] | Tensor | None = None,
    ) -> Tensor:
        """Corrupt a batch.

        Args:
            images: ``[B, 3, H, W]`` floats in [0, 1].
            severity: 1 (mild) to 5 (strong).
            seed: the seed of the corruption's randomness.
            sample_ids: one int per image (e.g. the dataset index), or ``None``.

        Returns:
            Detached corrupted images, same shape, dtype and device as ``images``, in [0, 1].

        Raises:
            ConfigError: bad images, a severity outside 1..5, a bad seed or bad sample ids.
        """
        check_images(images)
        severity = check_severity(severity)
        seed = check_int("seed", seed)
        ids = check_sample_ids(sample_ids, images.shape[0])
        ids = list(range(images.shape[0])) if ids is None else ids
        if images.numel() == 0:
            return images.detach().clone()
        seeds = [derive_seed(seed, sid) for sid in ids]
        with torch.no_grad():
            out = torch.cat(
                [
                    self._corrupt(image[None], severity, [image_seed])
                    for image, image_seed in zip(images.detach(), seeds, strict=True)
                ]
            )
        return out.to(images.dtype).clamp_(0.0, 1.0)

    def describe(self) -> dict[str, Any]:
        """A JSON-serialisable description: the name and the family."""
        return {"name": self.name, "family": self.family}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"
