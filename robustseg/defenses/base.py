"""The defense contract: :class:`Defense`, a training objective with its training attack.

A defense turns one training batch into a loss: ``defense.loss(model, images, labels,
sample_ids=...)`` returns ``(loss, logs)`` where ``logs`` carries each loss term by name
(``"ce_clean"``, ``"ce_adv"``, ``"hidden"``, ``"total"``, ...). The engine owns optimisers,
schedules, devices and checkpoints; a defense only computes the objective.

``loss`` is a template method that no defense overrides: a defense implements
:meth:`Defense.objective`, which receives the model, the clean batch, the adversarial
images and the batch's ``sample_ids`` (to seed noise per image), and, when it makes its
adversarial examples its own way, passes its attack object (anything callable as
``attack(model, images, labels, sample_ids=...)`` with a ``describe()``) as ``attack`` or
overrides :meth:`Defense.adversarial`.

Modes: adversarial examples are generated with the model in **eval** mode, so BatchNorm
running statistics are not polluted by the attack's forward passes and dropout does not make
the attack's gradients noisy; the loss forward passes then run in **train** mode. Afterwards
every submodule is back in the mode it had when ``loss`` was called (the engine sets train
mode; a frozen BatchNorm the user put in eval mode stays in eval mode).

The training attack is configurable: an attack object, a registry name (``"fgsm"``), a dict
``{"name": "pgd", "eps": 0.01, "steps": 3, ...}``, or ``None`` for the default, PGD (Madry et
al. 2018) in the L-inf ball of radius 0.01 in pixel space [0, 1], 3 steps, step size
``alpha = 2.5 * eps / steps``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import nn

from robustseg import _modes
from robustseg.attacks.creation import create_attack
from robustseg.errors import ConfigError
from robustseg.validation import check_int

if TYPE_CHECKING:
    from robustseg.attacks.base import Attack

__all__ = [
    "DEFAULT_TRAINING_ATTACK",
    "Defense",
    "SampleIds",
    "check_batch",
    "segmentation_ce",
]

#: One id per image of a batch (``epoch * len(dataset) + index`` in the engine), or ``None``.
SampleIds = Sequence[int] | torch.Tensor | None

#: The training attack used when a defense is given ``attack=None``.
DEFAULT_TRAINING_ATTACK: dict[str, Any] = {
    "name": "pgd",
    "eps": 0.01,
    "norm": "linf",
    "steps": 3,
    "alpha": 2.5 * 0.01 / 3,
}


def training_attack(attack: Attack | Mapping[str, Any] | str | None) -> Attack:
    """The training attack of ``attack`` (:func:`robustseg.attacks.create_attack`), or
    :data:`DEFAULT_TRAINING_ATTACK` for ``None``.

    Raises:
        ConfigError: a dict without ``"name"``, or something that is not an attack.
        UnknownNameError: an unknown attack name (with suggestions).
    """
    return create_attack(DEFAULT_TRAINING_ATTACK if attack is None else attack)


def check_batch(images: Any, labels: Any) -> None:
    """Check that ``images [B, 3, H, W]`` and ``labels [B, H, W]`` belong together.

    Raises:
        ConfigError: not tensors, wrong ranks, or sizes that do not match.
    """
    if not isinstance(images, torch.Tensor) or not isinstance(labels, torch.Tensor):
        raise ConfigError(
            f"Expected `images` and `labels` to be tensors, but got {type(images).__name__} "
            f"and {type(labels).__name__}"
        )
    if images.ndim != 4 or labels.ndim != 3:
        raise ConfigError(
            f"Expected `images` [B, 3, H, W] and `labels` [B, H, W], but got "
            f"{list(images.shape)} and {list(labels.shape)}"
        )
    if images.shape[0] != labels.shape[0] or images.shape[-2:] != labels.shape[-2:]:
        raise ConfigError(
            f"Expected `labels` of shape {[images.shape[0], *images.shape[-2:]]} to match "
            f"`images` {list(images.shape)}, but got {list(labels.shape)}"
        )


def segmentation_ce(
    logits: torch.Tensor, labels: torch.Tensor, *, ignore_index: int = 255
) -> torch.Tensor:
    """Pixel-wise cross-entropy averaged over the non-ignored pixels.

    Args:
        logits: ``[B, C, H, W]``.
        labels: ``[B, H, W]`` int64 with values in ``0..C-1`` or ``ignore_index``.
        ignore_index: label of pixels that do not count.

    Returns:
        A scalar; 0 (still connected to the graph) when every pixel is ignored, where
        ``F.cross_entropy`` would return NaN.
    """
    total = F.cross_entropy(logits.float(), labels, ignore_index=ignore_index, reduction="sum")
    count = (labels != ignore_index).sum().clamp_min(1)
    return total / count


class Defense:
    """Base class of defenses (training objectives).

    :meth:`loss` is the one implementation of the contract (a template method: subclasses
    do not override it): it checks the batch and the model (:meth:`check_model`), runs the
    training attack in eval mode (:meth:`adversarial`) when :attr:`uses_attack`, and
    evaluates :meth:`objective` in train mode. A subclass implements :meth:`objective` (the
    loss terms by name, ``"total"`` included; it receives the batch's ``sample_ids``) and
    extends :meth:`params`. A defense with its own way of making adversarial examples
    passes that attack object as ``attack`` to ``Defense.__init__`` (TRADES' KL attack) or
    overrides :meth:`adversarial` (``patch-at``). Use :meth:`eval_mode` around any other
    attack of the defense's own.

    Args:
        attack: the training attack: an attack object, a registry name, a dict
            ``{"name": ..., **params}``, or ``None`` for :data:`DEFAULT_TRAINING_ATTACK`
            (PGD, L-inf, eps 0.01, 3 steps). Ignored by defenses that use no attack.
        ignore_index: label of unlabeled pixels, left out of the cross-entropy.

    Attributes:
        name: the registry name.
        uses_attack: whether the objective needs adversarial examples.
        trains: whether the defense is a training objective at all; ``as-is`` is not (the
            model is evaluated as it is, see :func:`robustseg.engine.prepare_as_is`).
        attack: the training attack (``None`` when ``uses_attack`` is false).

    Raises:
        ConfigError: a bad ``ignore_index`` or ``attack``.
    """

    name: str = ""
    uses_attack: bool = True
    trains: bool = True

    def __init__(
        self,
        *,
        attack: Attack | Mapping[str, Any] | str | None = None,
        ignore_index: int = 255,
    ) -> None:
        self.ignore_index = check_int("ignore_index", ignore_index)
        self.attack: Attack | None = training_attack(attack) if self.uses_attack else None

    # ------------------------------------------------------------------ the contract
    def loss(
        self,
        model: nn.Module,
        images: torch.Tensor,
        labels: torch.Tensor,
        *,
        sample_ids: SampleIds = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """The training loss of one batch.

        Args:
            model: a :class:`~robustseg.models.SegModel` (or any module mapping images in
                [0, 1] to logits).
            images: ``[B, 3, H, W]`` in [0, 1].
            labels: ``[B, H, W]`` int64.
            sample_ids: one id per image, passed to the attack and to :meth:`objective` so
                that random starts and noise are reproducible per image (the engine passes
                ``epoch * len(dataset) + index``).

        Returns:
            ``(loss, logs)``: a scalar tensor to back-propagate and a dict of floats with each
            loss term by name, ``"total"`` included.

        Raises:
            ConfigError: a malformed batch, or a model the defense cannot work with.
        """
        check_batch(images, labels)
        self.check_model(model)
        adv = images
        if self.uses_attack:
            adv = self.adversarial(model, images, labels, sample_ids=sample_ids)
        with _modes.train_mode(model):
            terms = self.objective(model, images, labels, adv, sample_ids=sample_ids)
        return terms["total"], self.logs(terms)

    def objective(
        self,
        model: nn.Module,
        images: torch.Tensor,
        labels: torch.Tensor,
        adv: torch.Tensor,
        *,
        sample_ids: SampleIds = None,
    ) -> dict[str, torch.Tensor]:
        """The loss terms of one checked batch, computed in train mode (subclasses).

        Args:
            model: the model, in train mode.
            images: the clean images.
            labels: their labels.
            adv: the adversarial images (detached); the clean images when the defense uses
                no attack.
            sample_ids: the ids :meth:`loss` was given (``None`` without), e.g. to draw
                noise per image with :class:`robustseg.seeding.RandomSource`.

        Returns:
            Scalar tensors by name; ``"total"`` is the loss to back-propagate.

        Raises:
            NotImplementedError: the subclass does not implement it.
        """
        raise NotImplementedError

    def check_model(self, model: nn.Module) -> None:
        """Check that the defense can work with ``model`` (before training, and per batch).

        The default accepts any model; ``hidden-at`` resolves its layer names here.

        Raises:
            ConfigError: the model lacks something the defense needs.
        """

    def params(self) -> dict[str, Any]:
        """The defense's own parameters (JSON-serialisable), without the attack."""
        return {"ignore_index": self.ignore_index}

    def describe(self) -> dict[str, Any]:
        """What determines the training: name, every parameter as resolved (defaults
        included) and the training attack's own ``describe()`` (``None`` without one).

        The bench keys its cache on this, so a changed default gives a new training.
        """
        attack = self.attack.describe() if self.attack is not None else None
        return {"name": self.name, **self.params(), "attack": attack}

    # ------------------------------------------------------------------ helpers
    def adversarial(
        self,
        model: nn.Module,
        images: torch.Tensor,
        labels: torch.Tensor,
        *,
        sample_ids: SampleIds = None,
    ) -> torch.Tensor:
        """Adversarial images from the training attack, generated in eval mode (detached).

        Raises:
            ConfigError: the defense has no attack.
        """
        if self.attack is None:
            raise ConfigError(f"Defense '{self.name}' has no training attack")
        with _modes.eval_mode(model):
            adv = self.attack(model, images, labels, sample_ids=sample_ids)
        return adv.detach()

    def ce(self, logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """:func:`segmentation_ce` with this defense's ``ignore_index``."""
        return segmentation_ce(logits, labels, ignore_index=self.ignore_index)

    @staticmethod
    def train_mode(model: nn.Module) -> AbstractContextManager[None]:
        """Context manager: ``model`` in train mode for the block, modes restored after."""
        return _modes.train_mode(model)

    @staticmethod
    def eval_mode(model: nn.Module) -> AbstractContextManager[None]:
        """Context manager: ``model`` in eval mode for the block (e.g. for an own attack)."""
        return _modes.eval_mode(model)

    @staticmethod
    def logs(terms: Mapping[str, torch.Tensor]) -> dict[str, float]:
        """Detach the loss terms and turn them into floats with one device sync."""
        names = list(terms)
        values = torch.stack([terms[n].detach().float().reshape(()) for n in names]).tolist()
        return dict(zip(names, values, strict=True))

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params().items())
        return f"{type(self).__name__}({args})"
