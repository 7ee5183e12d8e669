"""Feature distances for hidden-distance adversarial training; registry ``DISTANCES``.

A distance compares the hidden features of clean images with those of their adversarial
counterparts: ``d(clean_feat, adv_feat) -> scalar tensor`` (differentiable, averaged over the
batch). Features are tensors ``[B, C, h, w]`` (or any ``[B, ...]``); both arguments must have
the same shape. ``hidden-at`` (:mod:`robustseg.defenses.hidden_at`) adds
``lambda * sum_l w_l * d(h_l(clean), h_l(adv))`` to its training loss.

Each entry is a class; ``DISTANCES.create(name, **params)`` returns a callable instance.
Two class attributes describe a distance for the contract tests (and for readers):
``symmetric`` (``d(a, b) == d(b, a)``) and ``zero_on_identical`` (``d(a, a) == 0``).

Example:
    >>> import torch
    >>> from robustseg import DISTANCES
    >>> d = DISTANCES.create("mse")
    >>> a = torch.ones(2, 4, 3, 3)
    >>> float(d(a, a)), float(d(a, torch.zeros_like(a)))
    (0.0, 1.0)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F

from robustseg.errors import ConfigError
from robustseg.registry import DISTANCES
from robustseg.validation import check_positive_float

__all__ = ["L1", "MSE", "Cosine", "Distance", "InfoNCE", "KLSoftmax", "check_feature_pair"]


def check_feature_pair(clean: Any, adv: Any, *, what: str = "distance") -> None:
    """Check that two feature tensors can be compared.

    Args:
        clean: features of the clean images, ``[B, ...]``.
        adv: features of the adversarial images, same shape.
        what: the name used in error messages.

    Raises:
        ConfigError: not tensors, fewer than 2 dimensions, or different shapes.
    """
    for arg, value in (("clean_feat", clean), ("adv_feat", adv)):
        if not isinstance(value, torch.Tensor):
            raise ConfigError(
                f"Expected argument `{arg}` of {what} to be a torch.Tensor, "
                f"but got {type(value).__name__}"
            )
        if value.ndim < 2:
            raise ConfigError(
                f"Expected argument `{arg}` of {what} to have a batch dimension and at least one "
                f"feature dimension ([B, C, ...]), but got shape {list(value.shape)}"
            )
    if clean.shape != adv.shape:
        raise ConfigError(
            f"Expected `clean_feat` and `adv_feat` of {what} to have the same shape, but got "
            f"{list(clean.shape)} and {list(adv.shape)}"
        )


class Distance:
    """Base class of feature distances: ``d(clean_feat, adv_feat) -> scalar``.

    Subclasses implement :meth:`compute`; ``__call__`` validates the shapes first.

    Attributes:
        name: the registry name.
        symmetric: whether ``d(a, b) == d(b, a)``.
        zero_on_identical: whether ``d(a, a) == 0``.
    """

    name: str = ""
    symmetric: bool = True
    zero_on_identical: bool = True

    def __call__(self, clean_feat: torch.Tensor, adv_feat: torch.Tensor) -> torch.Tensor:
        """The distance, a scalar tensor averaged over the batch.

        Args:
            clean_feat: features of the clean images ``[B, ...]``.
            adv_feat: features of the adversarial images, same shape.

        Returns:
            A 0-dim tensor that back-propagates into both arguments.

        Raises:
            ConfigError: invalid or mismatching shapes.
        """
        check_feature_pair(clean_feat, adv_feat, what=f"distance '{self.name}'")
        return self.compute(clean_feat, adv_feat)

    def compute(self, clean_feat: torch.Tensor, adv_feat: torch.Tensor) -> torch.Tensor:
        """The distance of validated features (implemented by subclasses)."""
        raise NotImplementedError

    def params(self) -> dict[str, Any]:
        """The parameters of this distance (JSON-serialisable)."""
        return {}

    def describe(self) -> dict[str, Any]:
        """Name and parameters, for config hashes and reports."""
        return {"name": self.name, **self.params()}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params().items())
        return f"{type(self).__name__}({args})"

    def checked(self, check: Callable[..., Any], name: str, value: Any, **options: Any) -> Any:
        """``check(name, value, **options)`` (a :mod:`robustseg.validation` check), with the
        distance named in its message: "Expected argument `eps` of distance 'cosine' ..."."""
        try:
            return check(name, value, **options)
        except ConfigError as exc:
            where = f"`{name}` of distance '{self.name}'"
            raise ConfigError(exc.message.replace(f"`{name}`", where, 1), hint=exc.hint) from None


class _Tempered(Distance):
    """A distance with one parameter, a temperature ``T > 0`` (each subclass sets the default)."""

    def __init__(self, temperature: float) -> None:
        self.temperature = self.checked(check_positive_float, "temperature", temperature)

    def params(self) -> dict[str, Any]:
        """``temperature``."""
        return {"temperature": self.temperature}


@DISTANCES.register("mse", description="Mean squared error between features.")
class MSE(Distance):
    """Mean squared error: ``d(a, b) = mean over all elements of (a - b)^2``.

    The mean runs over the batch and every feature element, so the value does not grow with
    the layer's size.
    """

    name = "mse"

    def compute(self, clean_feat: torch.Tensor, adv_feat: torch.Tensor) -> torch.Tensor:
        """``mean((a - b)^2)``."""
        return F.mse_loss(adv_feat, clean_feat, reduction="mean")


@DISTANCES.register("l1", description="Mean absolute difference between features.")
class L1(Distance):
    """Mean absolute error: ``d(a, b) = mean over all elements of |a - b|``."""

    name = "l1"

    def compute(self, clean_feat: torch.Tensor, adv_feat: torch.Tensor) -> torch.Tensor:
        """``mean(|a - b|)``."""
        return F.l1_loss(adv_feat, clean_feat, reduction="mean")


@DISTANCES.register("cosine", description="1 - cosine similarity of channel vectors.")
class Cosine(Distance):
    """Cosine distance ``1 - cos(a, b)``, averaged.

    With ``over="channel"`` (default) the cosine is taken between the channel vectors
    ``a[i, :, y, x]`` and ``b[i, :, y, x]`` at each position and averaged over positions and
    the batch: ``d = mean_{i,y,x} (1 - <a_iyx, b_iyx> / (|a_iyx| |b_iyx|))``. This compares
    what each location encodes, independent of the feature magnitude there. With
    ``over="sample"`` each sample's features are flattened into one vector:
    ``d = mean_i (1 - cos(vec(a_i), vec(b_i)))``. Where both vectors are zero (e.g. dead
    ReLU positions) the distance is defined as 0.

    Args:
        over: ``"channel"`` or ``"sample"``.
        eps: numerical floor for the norms.

    Raises:
        ConfigError: unknown ``over`` or non-positive ``eps``.
    """

    name = "cosine"

    def __init__(self, over: str = "channel", eps: float = 1e-8) -> None:
        if over not in ("channel", "sample"):
            raise ConfigError(
                f"Expected argument `over` of distance 'cosine' to be 'channel' or 'sample', "
                f"but got {over!r}"
            )
        self.over = over
        self.eps = self.checked(check_positive_float, "eps", eps)

    def params(self) -> dict[str, Any]:
        """``over`` and ``eps``."""
        return {"over": self.over, "eps": self.eps}

    def compute(self, clean_feat: torch.Tensor, adv_feat: torch.Tensor) -> torch.Tensor:
        """``mean(1 - cos)`` over channel vectors or flattened samples."""
        if self.over == "sample":
            a, b = clean_feat.flatten(1), adv_feat.flatten(1)
        else:
            a, b = clean_feat, adv_feat
        dot = (a * b).sum(dim=1)
        norm_a = a.norm(dim=1)
        norm_b = b.norm(dim=1)
        cos = dot / (norm_a * norm_b).clamp_min(self.eps)
        both_zero = (norm_a < self.eps) & (norm_b < self.eps)
        # Rounding can push cos slightly above 1 for identical vectors.
        distance = (1.0 - cos).clamp_min(0.0)
        return torch.where(both_zero, torch.zeros_like(cos), distance).mean()


@DISTANCES.register(
    "kl", description="KL divergence of softmax over the flattened feature map (authors' code)."
)
class KLSoftmax(_Tempered):
    """KL divergence between softmax distributions over each sample's flattened features.

    As in the authors' code of the hidden-loss paper (An et al. 2024): each sample's feature
    map is flattened to a vector of ``N = C*h*w`` values and turned into a distribution with a
    temperature ``T``; ``d = mean_i KL(softmax(vec(a_i)/T) || softmax(vec(b_i)/T))``, i.e.
    ``sum_n p_n (log p_n - log q_n)`` with ``p`` from the clean and ``q`` from the adversarial
    features. Not symmetric. No ``T^2`` factor is applied.

    Args:
        temperature: ``T > 0``; larger values flatten both distributions.

    Raises:
        ConfigError: non-positive temperature.
    """

    name = "kl"
    symmetric = False

    def __init__(self, temperature: float = 1.0) -> None:
        super().__init__(temperature)

    def compute(self, clean_feat: torch.Tensor, adv_feat: torch.Tensor) -> torch.Tensor:
        """``mean_i KL(softmax(a_i / T) || softmax(b_i / T))``."""
        log_p = F.log_softmax(clean_feat.flatten(1).float() / self.temperature, dim=1)
        log_q = F.log_softmax(adv_feat.flatten(1).float() / self.temperature, dim=1)
        return (log_p.exp() * (log_p - log_q)).sum(dim=1).mean()


@DISTANCES.register(
    "infonce", description="Symmetric InfoNCE on pooled features (clean/adv pairs as positives)."
)
class InfoNCE(_Tempered):
    """A mutual-information style contrastive loss (InfoNCE, van den Oord et al. 2018).

    Features are global-average-pooled over their spatial dimensions and L2-normalised:
    ``u_i = norm(GAP(a_i))``, ``v_j = norm(GAP(b_j))``; ``S_ij = <u_i, v_j> / T``. The clean
    and adversarial views of the same image, ``(u_i, v_i)``, are the positive pairs; the other
    images of the batch are the negatives. The loss is symmetric:
    ``d = (CE(S, I) + CE(S^T, I)) / 2`` with
    ``CE(S, I) = -mean_i log(exp(S_ii) / sum_j exp(S_ij))``.
    ``log(B) - d`` is the InfoNCE lower bound on the mutual information of the two views.

    Unlike the other distances it is not zero for identical inputs (the negatives still
    contribute), only smaller than for unrelated ones (``zero_on_identical = False``). It
    needs at least two images per batch.

    Args:
        temperature: ``T > 0`` (default 0.1).

    Raises:
        ConfigError: non-positive temperature; at call time, a batch of one.
    """

    name = "infonce"
    zero_on_identical = False

    def __init__(self, temperature: float = 0.1) -> None:
        super().__init__(temperature)

    def compute(self, clean_feat: torch.Tensor, adv_feat: torch.Tensor) -> torch.Tensor:
        """Symmetric InfoNCE of the pooled, normalised features."""
        batch = clean_feat.shape[0]
        if batch < 2:
            raise ConfigError(
                f"Distance 'infonce' needs at least 2 images per batch (the other images are "
                f"the negatives), but got a batch of {batch}",
                hint="use a batch size >= 2 or another distance",
            )
        u = clean_feat.float().flatten(2).mean(dim=2) if clean_feat.ndim > 2 else clean_feat
        v = adv_feat.float().flatten(2).mean(dim=2) if adv_feat.ndim > 2 else adv_feat
        u = F.normalize(u.float(), dim=1)
        v = F.normalize(v.float(), dim=1)
        logits = u @ v.T / self.temperature
        target = torch.arange(batch, device=logits.device)
        return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))
