"""robustseg-trades: the TRADES defense (Zhang et al. 2019) as a robustseg plugin.

This distribution adds the defense ``trades`` to robustseg's ``DEFENSES`` registry
(entry point group ``robustseg.defenses``) and its attack loss ``trades-kl`` to
``LOSSES`` (group ``robustseg.attack_losses``, so ``pgd`` can use it too). It is built
only on robustseg's public building blocks: the step loop
(:func:`robustseg.attacks.steps.iterate`), the random source
(:class:`robustseg.seeding.RandomSource`), the input and argument checks, and the one
defense contract: :class:`TradesDefense` implements ``objective`` and hands its KL attack
(:class:`TradesKLAttack`) to :class:`~robustseg.defenses.Defense`, which runs it. After
``pip install robustseg-trades``::

    >>> from robustseg import DEFENSES
    >>> defense = DEFENSES.create("trades", beta=6.0, eps=0.01, steps=3)
    >>> defense.describe()["attack"]["loss"]
    'trades-kl'
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from robustseg.attacks.checks import check_sample_ids
from robustseg.attacks.pgd import default_alpha
from robustseg.attacks.steps import iterate
from robustseg.defenses import Defense, SampleIds
from robustseg.errors import ConfigError
from robustseg.seeding import RandomSource
from robustseg.validation import (
    check_eps,
    check_int,
    check_nonnegative_float,
    check_positive_float,
)

__all__ = ["TradesDefense", "TradesKLAttack", "__version__", "trades_kl_loss"]

__version__ = "0.2.0"


def trades_kl_loss(
    logits: Tensor,
    labels: Tensor,
    *,
    clean_logits: Tensor,
    ignore_index: int,
    targeted: bool = False,
    **unused: Any,
) -> Tensor:
    """TRADES' robustness term: ``KL(p_clean || p_adv)`` per pixel, mean over valid pixels.

    ``p`` is the softmax over classes at each pixel (computed in float32). As an attack
    loss (``ATTACKS.create("pgd", loss="trades-kl")``) the step loop passes the clean
    logits, computed once without gradients; in the training loss they carry gradients.

    Args:
        logits: the adversarial logits ``[B, C, H, W]``.
        labels: ``[B, H, W]``; only their ``ignore_index`` pixels are used (left out).
        clean_logits: the logits of the clean images, like ``logits``.
        ignore_index: the label of unlabelled pixels.
        targeted: negate the term (the convention of targeted attack losses).
        **unused: the other attack-loss arguments (``step``, ``steps``).

    Returns:
        A scalar tensor.
    """
    valid = (labels != ignore_index).float()
    log_p = F.log_softmax(clean_logits.float(), dim=1)
    log_q = F.log_softmax(logits.float(), dim=1)
    kl = (log_p.exp() * (log_p - log_q)).sum(dim=1)
    value = (kl * valid).sum() / valid.sum().clamp_min(1)
    return -value if targeted else value


class TradesKLAttack:
    """TRADES' inner maximisation: L-inf PGD on :func:`trades_kl_loss` from a Gaussian start.

    The start is ``x + init_std * N(0, 1)`` clipped to [0, 1] (as in the authors' code),
    its noise drawn from a :class:`~robustseg.seeding.RandomSource`: per image from
    ``(seed, sample_id)`` with sample ids, else from ``seed`` for the batch. The steps are
    robustseg's (:func:`robustseg.attacks.steps.iterate`), with the clean prediction held
    fixed. :class:`~robustseg.defenses.Defense` calls it in eval mode and detaches the
    result.

    Args:
        eps: radius of the L-inf ball in pixel space.
        steps: PGD iterations on the KL.
        alpha: step size.
        init_std: standard deviation of the Gaussian start.
        seed: seed of the start's noise.
        ignore_index: label of unlabeled pixels, left out of the KL.
    """

    name = "trades-kl-pgd"

    def __init__(
        self, *, eps: float, steps: int, alpha: float, init_std: float, seed: int, ignore_index: int
    ) -> None:
        self.eps, self.steps, self.alpha = eps, steps, alpha
        self.init_std, self.seed, self.ignore_index = init_std, seed, ignore_index

    def __call__(
        self, model: nn.Module, images: Tensor, labels: Tensor, *, sample_ids: SampleIds = None
    ) -> Tensor:
        """The KL-maximising adversarial images, in the eps ball and in [0, 1].

        Raises:
            ConfigError: ``sample_ids`` of the wrong type or length.
        """
        images = images.detach()
        ids = check_sample_ids(sample_ids, images.shape[0])
        if self.eps == 0:
            return images.clone()
        noise = RandomSource(self.seed, ids, images.device).normal_(torch.empty_like(images))
        start = noise.mul_(self.init_std).add_(images).clamp_(0.0, 1.0)
        return iterate(
            model,
            trades_kl_loss,
            images,
            labels,
            start,
            eps=self.eps,
            alpha=self.alpha,
            steps=self.steps,
            norm="linf",
            ignore_index=self.ignore_index,
        )

    def describe(self) -> dict[str, Any]:
        """The attack's parameters, with the plugin's version (a release that changes the
        numbers retrains)."""
        return {
            "name": self.name,
            "loss": "trades-kl",
            "norm": "linf",
            "eps": self.eps,
            "steps": self.steps,
            "alpha": self.alpha,
            "init_std": self.init_std,
            "seed": self.seed,
            "version": __version__,
        }


class TradesDefense(Defense):
    """TRADES, Zhang et al. 2019, "Theoretically Principled Trade-off between Robustness and
    Accuracy", applied per pixel to segmentation.

    ``L = CE(f(x), y) + beta * mean_pixels KL(p(x) || p(x_adv))`` where ``p`` is the softmax
    over classes at each pixel and the mean runs over the non-ignored pixels
    (:func:`trades_kl_loss`). The adversarial example maximises that KL divergence (not
    the CE to the labels): :class:`TradesKLAttack`, robustseg's L-inf PGD in pixel space
    [0, 1] on :func:`trades_kl_loss`, started at ``x + init_std * N(0, 1)`` as in the
    authors' code, with the model in eval mode and the clean prediction ``p(x)`` held fixed
    during the attack. The loss forward passes (clean and adversarial) then run in train
    mode (:meth:`objective`, called by ``Defense.loss``).

    Norm: L-inf, radius ``eps`` (pixel space). The start's noise comes from a
    :class:`~robustseg.seeding.RandomSource`: per image from ``(seed, sample_id)`` with
    sample ids, else from ``seed`` for the batch, so training is reproducible.

    Args:
        beta: weight of the KL (robustness) term; the paper's CIFAR-10 value is 6.
        eps: radius of the L-inf ball in pixel space.
        steps: PGD iterations on the KL.
        alpha: step size; ``None`` for ``2.5 * eps / steps``.
        init_std: standard deviation of the Gaussian start (0.001 in the authors' code).
        seed: seed of the start's noise.
        attack: must be ``None``: TRADES makes its own adversarial examples (set ``eps``,
            ``steps`` and ``alpha`` instead).
        ignore_index: label of unlabeled pixels, left out of both terms.

    Raises:
        ConfigError: invalid arguments, or an ``attack`` given.
    """

    name = "trades"
    description = "TRADES (Zhang et al. 2019): CE(clean) + beta * per-pixel KL(clean || adv)."

    def __init__(
        self,
        *,
        beta: float = 6.0,
        eps: float = 0.01,
        steps: int = 3,
        alpha: float | None = None,
        init_std: float = 0.001,
        seed: int = 0,
        attack: Mapping[str, Any] | str | None = None,
        ignore_index: int = 255,
    ) -> None:
        if attack is not None:
            raise ConfigError(
                "Defense 'trades' makes its own KL-maximising adversarial examples and takes "
                f"no `attack`, but got {attack!r}",
                hint="set eps, steps and alpha of the trades defense instead",
            )
        ignore = check_int("ignore_index", ignore_index)
        self.beta = check_nonnegative_float("beta", beta)
        checked_eps = check_eps(eps, norm="linf")
        checked_steps = check_int("steps", steps, minimum=1)
        kl_attack = TradesKLAttack(
            eps=checked_eps,
            steps=checked_steps,
            alpha=(
                default_alpha(checked_eps, checked_steps)
                if alpha is None
                else check_positive_float("alpha", alpha)
            ),
            init_std=check_nonnegative_float("init_std", init_std),
            seed=check_int("seed", seed),
            ignore_index=ignore,
        )
        super().__init__(attack=kl_attack, ignore_index=ignore)
        self.kl_attack = kl_attack

    def params(self) -> dict[str, Any]:
        """``beta`` and ``ignore_index`` (the attack's parameters are under ``attack``)."""
        return {"beta": self.beta, **super().params()}

    def adversarial_kl(
        self, model: nn.Module, images: Tensor, labels: Tensor, *, sample_ids: SampleIds = None
    ) -> Tensor:
        """The KL-maximising adversarial images (eval mode, detached, in the eps ball).

        Args:
            model: the model being trained.
            images: clean images ``[B, 3, H, W]`` in [0, 1].
            labels: labels ``[B, H, W]`` (only their ignored pixels are used).
            sample_ids: per-image ids seeding the start's noise.

        Returns:
            The adversarial images (what ``Defense.adversarial`` makes with
            :class:`TradesKLAttack`).

        Raises:
            ConfigError: ``sample_ids`` of the wrong type or length.
        """
        return self.adversarial(model, images, labels, sample_ids=sample_ids)

    def objective(
        self,
        model: nn.Module,
        images: Tensor,
        labels: Tensor,
        adv: Tensor,
        *,
        sample_ids: SampleIds = None,
    ) -> dict[str, Tensor]:
        """``CE(clean) + beta * KL(p_clean || p_adv)``; logs ``ce_clean``, ``kl``, ``total``.

        Args:
            model: the model, in train mode.
            images: the clean images.
            labels: their labels.
            adv: the KL-maximising images (:class:`TradesKLAttack`).
            sample_ids: unused (the start's noise was drawn from them already).

        Returns:
            The terms ``ce_clean``, ``kl`` and ``total``.
        """
        logits_clean = model(images)
        logits_adv = model(adv)
        ce_clean = self.ce(logits_clean, labels)
        kl = trades_kl_loss(
            logits_adv, labels, clean_logits=logits_clean, ignore_index=self.ignore_index
        )
        return {"ce_clean": ce_clean, "kl": kl, "total": ce_clean + self.beta * kl}
