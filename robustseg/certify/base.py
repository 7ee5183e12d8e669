"""The certifier contract: :class:`Certifier`, its argument checks and the model checks.

A certifier is created with its parameters (``CERTIFIERS.create("segcertify", sigma=0.25,
n0=100, n=1000, alpha=0.001)``) and called on a model and a batch of images::

    result = certifier(model, images, radius=[0.0, 0.25], sample_ids=ids, seed=0)

returning a :class:`~robustseg.certify.result.CertifiedResult` whose ``predictions`` hold,
per radius, the certified class of every pixel or :data:`ABSTAIN`. Its ``describe()`` is
the JSON that determines a certification (a cache key).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from robustseg.errors import ConfigError
from robustseg.validation import check_nonnegative_float

if TYPE_CHECKING:
    from robustseg.certify.result import CertifiedResult
    from robustseg.defenses.base import SampleIds

__all__ = [
    "ABSTAIN",
    "CertificationWarning",
    "Certifier",
    "check_deterministic",
    "check_eval_mode",
    "check_radii",
]

#: The label of a pixel whose certificate abstains: robustseg's ignore index, so metrics
#: and drawings that skip ignored pixels skip it too.
ABSTAIN = 255


class CertificationWarning(UserWarning):
    """A certification that cannot succeed as asked (a radius no sample count supports)."""


def check_radii(radius: float | Sequence[float]) -> tuple[float, ...]:
    """``radius`` (one L2 radius or several) as a non-empty tuple of finite floats >= 0.

    Raises:
        ConfigError: a negative, non-finite or non-numeric radius, or none at all, naming
            ``radius``.
    """
    values = [radius] if isinstance(radius, int | float) else radius
    if isinstance(values, str | bytes) or not isinstance(values, Sequence) or not values:
        raise ConfigError(
            f"Expected argument `radius` to be an L2 radius >= 0 or a non-empty list of them, "
            f"but got {radius!r}"
        )
    return tuple(check_nonnegative_float("radius", r) for r in values)


def check_eval_mode(model: nn.Module) -> None:
    """Refuse a model with a submodule in train mode (active dropout, BatchNorm batch
    statistics): its prediction would depend on its own randomness or on the batch.

    Raises:
        ConfigError: naming the first such module.
    """
    if not isinstance(model, nn.Module):
        raise ConfigError(
            f"Expected `model` to be a torch.nn.Module, but got {type(model).__name__}"
        )
    for path, module in model.named_modules():
        if module.training:
            where = f"its submodule '{path}' ({type(module).__name__})" if path else "it"
            raise ConfigError(
                f"Expected argument `model` in eval mode for certification, but {where} is in "
                "train mode (dropout would be active, BatchNorm would use batch statistics)",
                hint="call model.eval() first: smoothing needs a deterministic base model",
            )


def check_deterministic(model: nn.Module, image: torch.Tensor) -> None:
    """Refuse a model whose prediction has randomness of its own: two forward passes on
    ``image [1, 3, H, W]`` must agree (up to float rounding of nondeterministic kernels).

    Raises:
        ConfigError: the two passes differ.
    """
    with torch.no_grad():
        first, second = model(image), model(image)
    scale = float(first.detach().abs().max()) + 1.0
    gap = float((first - second).abs().max())
    if not gap <= 1e-3 * scale:
        raise ConfigError(
            "Expected argument `model` to be deterministic, but two forward passes on the same "
            f"image differ by up to {gap:.3g} in the logits: it has randomness of its own "
            "(dropout applied in eval mode, noise layers, stochastic depth)",
            hint="turn the model's own randomness off; the smoothing noise is the certifier's",
        )


class Certifier:
    """Base class of certifiers (the registry ``CERTIFIERS``).

    A subclass sets :attr:`name`, checks its parameters in ``__init__``, implements
    :meth:`certify` and :meth:`params`. ``certifier(...)`` calls :meth:`certify`.

    Attributes:
        name: the registry name.
    """

    name: str = ""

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
        """Certify every pixel of ``images [B, 3, H, W]`` (pixel space [0, 1]) at each radius.

        Args:
            model: a segmentation model in eval mode, mapping images in [0, 1] to logits.
            images: the clean images.
            radius: one L2 radius (pixel space) or several; one set of samples serves all.
            sample_ids: one id per image, seeding its noise; ``None``: ``0 .. B - 1``.
            seed: the seed of the noise.
            batch_size: noisy samples per forward pass (``None``: the certifier's default).
            max_memory: a memory budget (bytes or text like ``"4GiB"``) the forward passes
                are split under.

        Returns:
            The certified predictions, per radius, and what they were computed from.
        """
        raise NotImplementedError

    def __call__(self, model: nn.Module, images: torch.Tensor, **kwargs: Any) -> CertifiedResult:
        """``certifier(model, images, radius=..., ...)`` is :meth:`certify`."""
        return self.certify(model, images, **kwargs)

    def params(self) -> dict[str, Any]:
        """The certifier's parameters (JSON-serialisable)."""
        return {}

    def describe(self) -> dict[str, Any]:
        """``{"name": ..., **params}``: what determines a certification besides the model,
        the images, the radii and the seed."""
        return {"name": self.name, **self.params()}

    def max_radius(self, pixels: int) -> float:
        """The largest radius this certifier can certify any pixel of a ``pixels``-pixel
        image at (``inf`` when unbounded)."""
        return math.inf

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params().items())
        return f"{type(self).__name__}({args})"
