"""The attack contract: :class:`Attack`.

An attack is built with its parameters and called on a model and a batch::

    adv = attack(model, images, labels)          # images [B,3,H,W] in [0,1], labels [B,H,W]

It returns detached adversarial images in [0, 1] inside the ``eps`` ball of its norm
around ``images``: the threat model is pixel space, L-inf by default, L2 optional (see
docs/concepts.md).

Guarantees every attack of robustseg keeps (and the contract tests check for every
entry of ``ATTACKS``, plugins included):

- the model's train/eval mode is not changed, the parameters' ``requires_grad`` flags
  are restored, and no parameter ``.grad`` is written (gradients are taken with
  ``torch.autograd.grad`` with respect to the input only);
- the same seed and the same input give the same output; with ``sample_ids`` an image's
  random start comes from a generator seeded by ``(seed, sample_id)``, so its result does
  not depend on its batch-mates or on the batch order (in eval mode);
- ``eps = 0`` returns the input;
- float32 and float64 images are attacked in their own dtype (the model sees its own),
  half-precision images are refused with a :class:`~robustseg.errors.ConfigError`.

The attack runs the model in whatever mode it is given. A model in train mode with
BatchNorm updates its running statistics on every attack forward and couples the images
of a batch: defenses that attack during training choose the mode they want (for example
``model.eval()`` around the attack) before calling it.
"""

from __future__ import annotations

import hashlib
import inspect
import logging
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from robustseg._precision import amp_context, check_amp
from robustseg.attacks._signature import fixing_init, public_signature
from robustseg.attacks.checks import check_attack_images, check_labels, check_sample_ids
from robustseg.attacks.forward import CheckedForward, attack_guard, no_valid_pixels
from robustseg.attacks.targets import check_target, make_target
from robustseg.errors import AttackError, ConfigError
from robustseg.seeding import RandomSource
from robustseg.validation import NORMS, check_bool, check_eps, check_int, check_norm, check_seed

__all__ = ["Attack", "declared_iterations"]

logger = logging.getLogger(__name__)


def declared_iterations(entry: Any, args: Mapping[str, Any]) -> int | None:
    """The iterations an ATTACKS entry (a class, or a factory carrying the attributes of
    :class:`Attack`) runs with ``args``: its :attr:`~Attack.iteration_argument` as given,
    else :attr:`~Attack.default_iterations`, else that argument's default in the entry's
    signature; ``None`` when none of them says.

    Example:
        >>> from robustseg import ATTACKS
        >>> pgd = ATTACKS.get("pgd")
        >>> declared_iterations(pgd, {}), declared_iterations(pgd, {"steps": 3})
        (10, 3)
    """
    argument = getattr(entry, "iteration_argument", None)
    fixed = getattr(entry, "default_iterations", None)
    if argument is None:
        return fixed
    value = args.get(argument)
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    if fixed is not None:
        return int(fixed)
    try:
        parameter = inspect.signature(entry).parameters.get(argument)
    except (TypeError, ValueError):
        return None
    default = None if parameter is None else parameter.default
    return default if isinstance(default, int) and not isinstance(default, bool) else None


class Attack(ABC):
    """Base class of robustseg's attacks (pixel space [0, 1]).

    Subclasses implement :meth:`_perturb`; :meth:`__call__` does the validation, the
    target, the random source, the model guard and the final checks. A subclass's
    ``__init__`` takes its own parameters and ``**common`` for these (passed on with
    ``super().__init__(**common)``), or sets :attr:`fixed_parameters` and has no
    ``__init__``; its public signature (what ``ATTACKS.create`` checks arguments
    against) lists both, so each parameter is written once.

    Args:
        eps: radius of the threat ball in pixel space (L-inf: in [0, 1]; 0.01 = 2.55/255).
        norm: ``"linf"`` (default) or ``"l2"``.
        ignore_index: label value of unlabelled pixels; they do not count in the loss.
        seed: seed of the random start (see :meth:`__call__` for ``sample_ids``).
        targeted: drive predictions towards a target instead of away from the labels.
            Implied when ``target`` is given.
        target: a target mask ``[B, H, W]`` or a named goal (``"obstacle-to-free"``,
            ``"free-to-obstacle"``, see :mod:`robustseg.attacks.targets`). A
            ``target_mask`` passed at call time overrides it.
        free_class: the free-space class index used by the named goals.
        amp: mixed precision for the model's passes: ``"bf16"`` (CPU or CUDA),
            ``"fp16"`` (CUDA only) or ``None`` (the model's own dtype). The iterate,
            the steps and the projection stay in the images' dtype, so the result is
            inside the eps ball exactly.

    Raises:
        ConfigError: an invalid argument, naming it.
    """

    #: The registry name of the attack (``"pgd"``, ``"ta:PGD"`` ...).
    name: str = "attack"
    #: The norms this attack supports.
    norms: ClassVar[tuple[str, ...]] = NORMS
    #: Parent parameters this subclass fixes (left out of its signature, refused when
    #: given): BIM fixes ``random_start=False, restarts=1``, SegPGD ``loss="segpgd"``.
    fixed_parameters: ClassVar[Mapping[str, Any]] = {}

    # What the bench reads about the attack (robustseg.attacks.traits): declared here,
    # so that no module outside ``attacks`` knows an attack by its name.
    #: The threat family: ``"lp"`` (an eps ball, per image), ``"universal"`` or
    #: ``"patch"`` (a :class:`~robustseg.attacks.fitted.FittedAttack`, fitted on the
    #: training split; a patch's column is its ``area``).
    threat_family: ClassVar[str] = "lp"
    #: The argument that counts the attack's iterations (``"steps"``), ``None`` when none
    #: does; the diagnostics' ``more-iterations`` check doubles it.
    iteration_argument: ClassVar[str | None] = None
    #: The iterations an image costs when :attr:`iteration_argument` is not given:
    #: ``None`` reads the default of that argument in the signature (or, without an
    #: iteration argument, says the count is unknown); FGSM declares 1.
    default_iterations: ClassVar[int | None] = None
    #: Rank as the diagnostics' reference attack: the ranked attack of highest rank in a
    #: grid is the reference; 0: never preferred (the first listed serves without one).
    strength_rank: ClassVar[int] = 0
    #: Whether the attack uses no gradient: the diagnostics' ``gradient-free`` check.
    gradient_free: ClassVar[bool] = False
    #: The fewest classes the model must predict for the attack to run.
    min_classes: ClassVar[int] = 2
    #: ``strong`` adds the attack on test splits of at least this many classes
    #: (``None``: never).
    strong_min_classes: ClassVar[int | None] = None
    #: Whether ``strong_steps`` sets :attr:`iteration_argument` when ``strong`` adds it.
    takes_strong_steps: ClassVar[bool] = False
    #: An importable module the attack needs beyond robustseg's own dependencies
    #: (``None``: none); ``strong`` leaves it out when the module is not installed.
    requires: ClassVar[str | None] = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        parent = cls.__mro__[1]
        if "fixed_parameters" in cls.__dict__ and "__init__" not in cls.__dict__:
            cls.__init__ = fixing_init(cls, parent)  # type: ignore[method-assign]
        cls.__signature__ = public_signature(cls, parent)  # type: ignore[attr-defined]

    def __init__(
        self,
        *,
        eps: float = 0.01,
        norm: str = "linf",
        ignore_index: int = 255,
        seed: int = 0,
        targeted: bool = False,
        target: str | torch.Tensor | None = None,
        free_class: int = 1,
        amp: str | None = None,
    ) -> None:
        self.norm = check_norm(norm, choices=self.norms)
        self.eps = check_eps(eps, norm=self.norm)
        self.ignore_index = check_int("ignore_index", ignore_index)
        self.seed = check_seed("seed", seed)
        self.target = check_target(target)
        self.targeted = check_bool("targeted", targeted) or self.target is not None
        self.free_class = check_int("free_class", free_class, minimum=0)
        self.amp = check_amp(amp)

    @classmethod
    def iterations_per_image(cls, args: Mapping[str, Any]) -> int | None:
        """The gradient iterations an image costs when created with ``args``.

        What the sanity checks compare (an attack with more iterations should not leave a
        higher mIoU). The default reads :attr:`iteration_argument` (given, or its default)
        and :attr:`default_iterations`; a gradient-free attack counts none (``None``).
        Override it where one argument does not say it (``sea``: per loss).

        Args:
            args: the arguments the attack is created with (a bench spec's ``args``).

        Returns:
            The count, or ``None`` when the attack does not say.
        """
        return None if cls.gradient_free else declared_iterations(cls, args)

    # ------------------------------------------------------------------ to implement
    @abstractmethod
    def _perturb(
        self, forward: CheckedForward, images: Tensor, labels: Tensor, rng: RandomSource
    ) -> Tensor:
        """The adversarial images (called with gradients enabled and the model guarded).

        Args:
            forward: ``forward(x) -> logits [B, C, H, W]``; the first call validates.
            images: the clean images, detached.
            labels: the labels the loss uses: the ground truth, or the target mask when
                :attr:`targeted` (pixels equal to ``ignore_index`` do not count).
            rng: fills random starts reproducibly (per image with ``sample_ids``).
        """

    def _parameters(self) -> dict[str, Any]:
        """The parameters :meth:`describe` reports besides the common ones."""
        return {}

    # ------------------------------------------------------------------ the contract
    def __call__(
        self,
        model: nn.Module,
        images: Tensor,
        labels: Tensor,
        *,
        target_mask: Tensor | None = None,
        sample_ids: Sequence[int] | Tensor | None = None,
    ) -> Tensor:
        """Attack a batch.

        Args:
            model: a :class:`~robustseg.models.SegModel` or any module returning dense
                logits (a tensor, ``.logits`` or ``{"out": ...}``), in train or eval mode.
            images: ``[B, 3, H, W]`` float32 or float64 in [0, 1].
            labels: ``[B, H, W]`` integer class indices or ``ignore_index``.
            target_mask: for targeted attacks, the target ``[B, H, W]`` (overrides the
                ``target`` given at construction).
            sample_ids: one int per image (e.g. the dataset index). When given, image
                ``i``'s random start is drawn from a generator seeded by
                ``(seed, sample_ids[i])``; otherwise one generator seeded by ``seed``
                serves the whole call.

        Returns:
            Detached adversarial images, same shape and dtype as ``images``, in [0, 1]
            and within ``eps`` of ``images`` in the attack's norm.

        Raises:
            ConfigError: bad images (float16 / bfloat16 included), labels, target or
                sample ids; ``amp="fp16"`` with images not on CUDA; label values the
                model cannot predict (checked after the first forward).
            AttackError: the model outputs NaN or constant logits.
        """
        images, checks, ids = self._check_call(model, images, labels, target_mask, sample_ids)
        loss_labels = checks.get("target_mask", checks.get("target", checks["labels"]))
        if self.eps == 0.0 or images.numel() == 0:
            return images.clone()
        if no_valid_pixels(loss_labels, self.ignore_index):
            logger.info("%s: every pixel is ignored; returning the clean images", self.name)
            return images.clone()
        forward = CheckedForward(model, checks, ignore_index=self.ignore_index)
        rng = RandomSource(self.seed, ids, images.device)
        precision = amp_context(self.amp, images.device)
        # Works under no_grad and inference_mode too (evaluation loops often use them).
        with attack_guard(model), torch.inference_mode(False), torch.enable_grad():
            if images.is_inference() or loss_labels.is_inference():
                images, loss_labels = images.clone(), loss_labels.clone()
            with precision:
                adv = self._perturb(forward, images, loss_labels, rng).detach()
        if bool(torch.isnan(adv).any()):
            raise AttackError(
                "model output is NaN (the attack's gradient became NaN)",
                hint="check the model for numerically unstable layers at these inputs",
            )
        return adv

    def _check_call(
        self,
        model: Any,
        images: Any,
        labels: Any,
        target_mask: Any,
        sample_ids: Any,
    ) -> tuple[Tensor, dict[str, Tensor], list[int] | None]:
        """The detached images, the label tensors by name, and the sample ids.

        The label tensors are ``labels`` and, for targeted attacks, the goal under
        ``"target_mask"`` (given at call time) or ``"target"``.
        """
        if not isinstance(model, nn.Module):
            raise ConfigError(
                f"Expected `model` to be a torch.nn.Module, but got {type(model).__name__}"
            )
        check_attack_images(images)
        labels = check_labels(labels, images)
        ids = check_sample_ids(sample_ids, images.shape[0])
        goal = self._resolve_target(labels, target_mask, images)
        checks = {"labels": labels}
        if goal is not None:
            checks["target_mask" if target_mask is not None else "target"] = goal
        return images.detach(), checks, ids

    def _resolve_target(
        self, labels: Tensor, target_mask: Tensor | None, images: Tensor
    ) -> Tensor | None:
        if target_mask is not None:
            if not self.targeted:
                raise ConfigError(
                    f"Got `target_mask` for the untargeted attack '{self.name}'",
                    hint="create the attack with targeted=True",
                )
            return check_labels(target_mask, images, name="target_mask")
        if not self.targeted:
            return None
        if self.target is None:
            raise ConfigError(
                f"The targeted attack '{self.name}' needs a target",
                hint="pass target='obstacle-to-free' (or a mask) to the attack, "
                "or target_mask=... to the call",
            )
        if isinstance(self.target, str):
            return make_target(
                self.target, labels, free_class=self.free_class, ignore_index=self.ignore_index
            )
        return check_labels(self.target, images, name="target")

    def describe(self) -> dict[str, Any]:
        """A JSON-serialisable description: the name and every parameter (cache hashes).

        A mask ``target`` is described by its shape and SHA-1.
        """
        target: Any = self.target
        if isinstance(target, torch.Tensor):
            digest = hashlib.sha1(target.detach().cpu().long().numpy().tobytes()).hexdigest()
            target = {"mask_shape": list(target.shape), "sha1": digest}
        return {
            "name": self.name,
            "eps": self.eps,
            "norm": self.norm,
            **self._parameters(),
            "targeted": self.targeted,
            "target": target,
            "free_class": self.free_class,
            "ignore_index": self.ignore_index,
            "seed": self.seed,
            "amp": self.amp,
        }

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self.describe().items() if k != "name")
        return f"{type(self).__name__}({params})"
