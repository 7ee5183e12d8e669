"""Noisy predictions of a model and their per-pixel class counts, reproducible per image.

Sample ``j`` of an image with id ``sample_id`` is ``image + sigma * noise`` where ``noise``
is drawn in pixel space from a generator seeded with ``derive_seed(seed, sample_id, j)``
(:func:`sample_noise`), not clipped to [0, 1]. Every sample has its own seed, so a sample
is the same whatever the batch size, the micro-batches, the other images of the batch or
the device's number of samples per forward pass; an independent implementation gets the
very same noisy images from :func:`sample_noise` (or the predictions from
:func:`noisy_predictions`). SegCertify's selection samples are ``j = 0 .. n0 - 1``, its
estimation samples ``j = n0 .. n0 + n - 1``.

:class:`Sampler` runs the samples of one image in batches of ``batch_size`` forward
passes, each split into micro-batches under a memory budget
(:class:`robustseg.engine.microbatch.MicroBatcher`), and counts the predicted classes per
pixel with one ``bincount`` per batch and group of samples.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from robustseg.engine.microbatch import MicroBatcher
from robustseg.errors import ConfigError, NumericalError
from robustseg.metrics import predicted_labels
from robustseg.models.base import unchecked_inputs
from robustseg.seeding import derive_seed

__all__ = ["Sampler", "noisy_predictions", "sample_noise"]


def sample_noise(
    out: torch.Tensor,
    *,
    seed: int,
    sample_id: int,
    first: int,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Fill ``out [k, ...]`` with the standard normal noise of samples ``first .. first + k - 1``.

    Args:
        out: the tensor to fill (one row per sample), on the device the noise is drawn on.
        seed: the certification's seed.
        sample_id: the image's id.
        first: the index of the first sample (row 0).
        generator: a generator on ``out``'s device to reuse (one is made otherwise).

    Returns:
        ``out``, filled in place.
    """
    generator = generator or torch.Generator(device=out.device)
    for row, tensor in enumerate(out):
        generator.manual_seed(derive_seed(seed, sample_id, first + row))
        tensor.normal_(generator=generator)
    return out


def noisy_predictions(
    model: nn.Module,
    image: torch.Tensor,
    *,
    sigma: float,
    seed: int,
    sample_id: int,
    first: int,
    count: int,
) -> torch.Tensor:
    """The model's predicted classes on samples ``first .. first + count - 1`` of one image.

    What :func:`robustseg.certify.certify` counts, as one batch: ``[count, H, W]`` int64.
    For independent re-implementations and tests; ``model`` must be in eval mode.
    """
    noise = torch.empty((count, *image.shape), device=image.device, dtype=image.dtype)
    noisy = sample_noise(noise, seed=seed, sample_id=sample_id, first=first).mul_(sigma)
    with torch.no_grad(), unchecked_inputs(model):
        return predicted_labels(model(noisy.add_(image)))


class Sampler:
    """Counts a model's predicted classes per pixel over noisy samples of one image.

    Args:
        model: the model, in eval mode.
        sigma: the noise's standard deviation in pixel space.
        seed: the seed of the noise.
        batch_size: samples per batch of forward passes.
        batcher: splits each batch into micro-batches under the memory budget.

    Attributes:
        num_classes: the model's number of classes, known after the first batch.
    """

    def __init__(
        self, model: nn.Module, *, sigma: float, seed: int, batch_size: int, batcher: MicroBatcher
    ) -> None:
        self.model, self.sigma, self.seed = model, sigma, seed
        self.batch_size, self.batcher = batch_size, batcher
        self.num_classes: int | None = None
        self._generator: torch.Generator | None = None

    def counts(
        self, image: torch.Tensor, sample_id: int, groups: Sequence[int]
    ) -> list[torch.Tensor]:
        """Per-pixel class counts ``[C, H * W]`` (int64) of consecutive groups of samples.

        Samples ``0 .. sum(groups) - 1`` run in batches of ``batch_size`` whatever the
        groups (SegCertify's ``(n0, n)``: a batch may hold the last selection samples and
        the first estimation ones); group ``g`` counts the ``groups[g]`` samples after the
        earlier groups'.

        Raises:
            NumericalError: the model returned NaN or infinite logits on a noisy sample.
        """
        pixels = image.shape[-2] * image.shape[-1]
        bounds = [sum(groups[:g]) for g in range(len(groups) + 1)]
        totals: list[torch.Tensor | None] = [None] * len(groups)
        for start in range(0, bounds[-1], self.batch_size):
            size = min(self.batch_size, bounds[-1] - start)

            def step(a: int, b: int, start: int = start) -> None:
                index = self._classify(image, sample_id, start + a, b - a)
                found = {}
                for g in range(len(groups)):  # the batch's rows of each group
                    rows = index[max(bounds[g] - start - a, 0) : max(bounds[g + 1] - start - a, 0)]
                    if rows.numel():
                        length = int(self.num_classes or 0) * pixels
                        found[g] = torch.bincount(rows.reshape(-1), minlength=length)
                for g, counted in found.items():  # only once the whole slice succeeded
                    previous = totals[g]
                    totals[g] = counted if previous is None else previous + counted

            self.batcher.run(size, pixels, step)
        empty = torch.zeros(int(self.num_classes or 0) * pixels, dtype=torch.long)
        return [(empty if t is None else t).view(-1, pixels) for t in totals]

    def _classify(self, image: torch.Tensor, sample_id: int, first: int, size: int) -> torch.Tensor:
        """``class * pixels + pixel`` of each pixel's prediction on samples
        ``first .. first + size - 1``: ``[size, H * W]``."""
        if self._generator is None or self._generator.device != image.device:
            self._generator = torch.Generator(device=image.device)
        noise = torch.empty((size, *image.shape), device=image.device, dtype=image.dtype)
        sample_noise(
            noise, seed=self.seed, sample_id=sample_id, first=first, generator=self._generator
        )
        logits = self.model(noise.mul_(self.sigma).add_(image))
        if not bool(torch.isfinite(logits).all()):
            raise NumericalError(
                f"The model returned NaN or infinite logits on noisy samples {first}.."
                f"{first + size - 1} of image {sample_id} (sigma {self.sigma})",
                hint="check the model on inputs outside [0, 1]; smoothing adds unclipped noise",
            )
        classes = int(logits.shape[1])
        if self.num_classes is None:
            self.num_classes = classes
        elif classes != self.num_classes:
            raise ConfigError(
                f"The model returned {classes} classes where it returned {self.num_classes} before"
            )
        if tuple(logits.shape[-2:]) != tuple(image.shape[-2:]):
            raise ConfigError(
                f"Expected the model's logits at the input size {list(image.shape[-2:])}, but "
                f"got {list(logits.shape[-2:])}",
                hint="wrap the model with robustseg.models.wrap_module (it upsamples)",
            )
        pixels = logits.shape[-2] * logits.shape[-1]
        where = torch.arange(pixels, device=logits.device)
        return predicted_labels(logits).view(size, pixels) * pixels + where
