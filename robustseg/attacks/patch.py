"""The adversarial floor patch: ``patch`` in ``ATTACKS``.

One printed patch, optimised on training scenes and laid on the floor of others, as in
Nesti et al., "Evaluating the Robustness of Semantic Segmentation for Autonomous Driving
against Real-World Adversarial Patch Attacks" (WACV 2022): the patch is optimised under
expectation over transformation (EOT, Athalye et al. 2018) with a random position on the
free space, scale, rotation, the perspective of a forward-looking camera, brightness,
contrast, blur and noise, drawn per image and per step (see :mod:`robustseg.attacks._eot`).

Goals (the ``target`` argument): ``None`` (untargeted: maximise the cross-entropy on the
scene), ``"obstacle-to-free"`` (obstacle pixels around and behind the patch become free:
the robot drives into them) and ``"free-to-obstacle"`` (a phantom obstacle: the patch and
the free space around it look blocked). The patch pixels replace image pixels: there is
no eps ball. ``eps`` and ``norm`` are fixed to ``1.0`` and ``"linf"`` (the whole pixel
range, so the attack contract's ball is the trivial one), refused as arguments and left out
of :meth:`~Patch.describe`: the budget is ``area`` (or ``patch_size``).

Example:
    >>> from robustseg import ATTACKS
    >>> attack = ATTACKS.create("patch", area=0.05, steps=10)
    >>> attack.describe()["area"], "eps" in attack.describe(), attack.eps
    (0.05, False, 1.0)
"""

from __future__ import annotations

import importlib
import math
import os
from pathlib import Path
from types import ModuleType
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from robustseg._atomic import atomic_write
from robustseg.attacks import _eot
from robustseg.attacks._printable import PRINTABLE_RANGE, non_printability, total_variation
from robustseg.attacks.checks import check_attack_images, check_labels
from robustseg.attacks.fitted import PERTURBATION, FittedAttack
from robustseg.attacks.forward import CheckedForward
from robustseg.errors import ConfigError, MissingDependencyError
from robustseg.registry import ATTACKS
from robustseg.seeding import RandomSource
from robustseg.validation import (
    check_bool,
    check_float,
    check_nonnegative_float,
    check_positive_float,
    check_positive_int,
    unknown_choice,
)

__all__ = ["INSTALL_HINT", "Patch", "import_kornia"]

INSTALL_HINT = "pip install 'robustseg[patch]'"
PLACEMENTS = ("free", "anywhere")
NO_FREE_SPACE = ("skip", "anywhere")
OPTIMIZERS = ("adam", "sign")
_ADAM_BETAS = (0.9, 0.999)


def import_kornia() -> ModuleType:
    """Import kornia (the warps and photometric transforms of the patch).

    Raises:
        MissingDependencyError: it is not installed (with the install command as hint).
    """
    try:
        kornia = importlib.import_module("kornia")
    except ImportError as exc:
        message = f"The patch attack needs the package kornia ({exc})"
        raise MissingDependencyError(message, hint=INSTALL_HINT) from None
    return kornia


def _choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise unknown_choice(f"`{name}`", str(value), choices)
    return value


def _check_size(patch_size: Any, area: Any) -> tuple[int | None, float | None]:
    if patch_size is not None and area is not None:
        raise ConfigError(
            "Expected one of `patch_size` and `area`, but got both",
            hint="give the side in pixels (patch_size) or the fraction of the image (area)",
        )
    if patch_size is not None:
        return check_positive_int(patch_size, "patch_size", low=2), None
    value = 0.05 if area is None else area
    number = not isinstance(value, bool) and isinstance(value, (int, float))
    if not number or not 0.0 < float(value) < 1.0:
        raise ConfigError(
            f"Expected argument `area` to be a float in (0, 1), but got {value!r}",
            hint="area is the fraction of the image the patch covers: 0.05 for 5 %",
        )
    return None, float(value)


def _check_goal(target: Any, targeted: bool) -> None:
    if isinstance(target, torch.Tensor):
        raise ConfigError(
            "Expected argument `target` of 'patch' to be a goal name, but got a mask",
            hint="use target='obstacle-to-free' or 'free-to-obstacle' (the goal follows "
            "the patch's placement)",
        )
    if targeted and target is None:
        raise ConfigError(
            "The targeted attack 'patch' needs a target goal",
            hint="pass target='obstacle-to-free' or target='free-to-obstacle'",
        )


def _check_ranges(scale: Any, **values: Any) -> _eot.EOTRanges:
    if not isinstance(scale, (tuple, list)) or len(scale) != 2:
        raise ConfigError(f"Expected argument `scale` to be a pair (low, high), but got {scale!r}")
    low, high = (check_positive_float("scale", v) for v in scale)
    if low > high:
        raise ConfigError(f"Expected argument `scale` with low <= high, but got {list(scale)}")
    floats = {k: check_nonnegative_float(k, values[k]) for k in ("rotation", "brightness", "noise")}
    return _eot.EOTRanges(
        scale=(low, high),
        perspective=check_bool("perspective", values["perspective"]),
        horizon=check_float("horizon", values["horizon"], low=0.0, high=0.9),
        contrast=check_float("contrast", values["contrast"], low=0.0, high=1.0),
        blur=check_float("blur", values["blur"], low=0.0, high=10.0),
        **floats,
    )


@ATTACKS.register(
    "patch",
    description="Adversarial floor patch under EOT (Nesti et al. 2022), universal over "
    "scenes, printable; needs kornia.",
)
class Patch(FittedAttack):
    """An adversarial patch on the floor, fitted on training scenes (Nesti et al. 2022).

    Args:
        area: the patch's size as a fraction of the image, in (0, 1) (default 0.05): a
            square of side ``round(sqrt(area * H * W))`` pixels for ``H x W`` images; with
            ``perspective`` the floor square that covers that much seen on the bottom row
            (smaller further up: :attr:`mean_coverage` says what it covered).
        patch_size: the side in pixels instead of ``area``.
        placement: ``"free"`` (the centre on a free-space pixel, the patch clipped to the
            free space: what is not floor hides it) or ``"anywhere"``.
        no_free_space: for an image without free space under ``"free"``: ``"skip"``
            (left clean and counted in :attr:`skipped`) or ``"anywhere"``.
        optimizer: ``"adam"`` or ``"sign"`` (signed gradient steps of size ``lr``).
        lr: the step size.
        reach: targeted goals count the pixels within ``reach`` patch sizes of the
            patch's bounding box (``None``: the whole image).
        printable: keep the colours in the printable range
            (:data:`~robustseg.attacks._printable.PRINTABLE_RANGE`).
        nps: weight of the non-printability score penalty (Sharif et al. 2016).
        tv: weight of the total-variation penalty.
        scale, rotation, perspective, horizon, brightness, contrast, blur, noise: the EOT
            ranges (:class:`~robustseg.attacks._eot.EOTRanges`: scale factor pair,
            degrees, camera perspective on/off, horizon row fraction, additive
            brightness, relative contrast, blur sigma in pixels, noise std).
        **common: ``steps`` (of :meth:`fit`), ``seed``, ``target`` (a goal name),
            ``targeted``, ``free_class``, ``ignore_index``, ``amp``.

    Raises:
        ConfigError: an invalid argument (an area outside (0, 1), an unknown goal or
            placement ...), naming it.
        MissingDependencyError: kornia is not installed.
    """

    name = "patch"
    threat_family = "patch"
    fixed_parameters: ClassVar[dict[str, Any]] = {"eps": 1.0, "norm": "linf"}

    def __init__(
        self,
        *,
        area: float | None = None,
        patch_size: int | None = None,
        placement: str = "free",
        no_free_space: str = "skip",
        optimizer: str = "adam",
        lr: float = 0.01,
        reach: float | None = 1.0,
        printable: bool = False,
        nps: float = 0.0,
        tv: float = 0.0,
        scale: tuple[float, float] = (0.9, 1.1),
        rotation: float = 20.0,
        perspective: bool = True,
        horizon: float = 0.4,
        brightness: float = 0.1,
        contrast: float = 0.1,
        blur: float = 1.0,
        noise: float = 0.02,
        **common: Any,
    ) -> None:
        for key in self.fixed_parameters:
            if key in common:
                raise ConfigError(
                    f"Attack 'patch' fixes `{key}` = {self.fixed_parameters[key]!r}",
                    hint="a patch replaces pixels: its budget is `area` (or `patch_size`)",
                )
        super().__init__(**common, **self.fixed_parameters)
        _check_goal(self.target, self.targeted)
        self.patch_size, self.area = _check_size(patch_size, area)
        self.placement = _choice("placement", placement, PLACEMENTS)
        self.no_free_space = _choice("no_free_space", no_free_space, NO_FREE_SPACE)
        self.optimizer = _choice("optimizer", optimizer, OPTIMIZERS)
        self.lr = check_positive_float("lr", lr)
        self.reach = None if reach is None else check_nonnegative_float("reach", reach)
        self.printable = check_bool("printable", printable)
        self.nps = check_nonnegative_float("nps", nps)
        self.tv = check_nonnegative_float("tv", tv)
        self.ranges = _check_ranges(
            scale, rotation=rotation, perspective=perspective, horizon=horizon,
            brightness=brightness, contrast=contrast, blur=blur, noise=noise,
        )  # fmt: skip
        import_kornia()
        #: Images left clean by :meth:`__call__` / :meth:`place` (no free space, "skip").
        self.skipped = 0
        #: Image draws of the last :meth:`fit` left without the patch (one per image and step).
        self.fit_skipped = 0
        self._seen: list[float] = [0.0, 0]  # coverage summed, images with the patch
        self._moments: tuple[Tensor, Tensor] | None = None

    def _parameters(self) -> dict[str, Any]:
        return {
            **super()._parameters(),
            "area": self.area,
            "patch_size": self.patch_size,
            "placement": self.placement,
            "no_free_space": self.no_free_space,
            "optimizer": self.optimizer,
            "lr": self.lr,
            "reach": self.reach,
            "printable": self.printable,
            "nps": self.nps,
            "tv": self.tv,
            **_eot.describe_ranges(self.ranges),
        }

    def describe(self) -> dict[str, Any]:
        """As :meth:`Attack.describe <robustseg.attacks.base.Attack.describe>`, without
        ``eps`` and ``norm`` (fixed, not parameters of a patch): ``area`` is its budget."""
        described = super().describe()
        for key in self.fixed_parameters:
            described.pop(key, None)
        return described

    def _resolve_target(self, labels: Tensor, target_mask: Tensor | None, images: Tensor) -> None:
        """The goal is built from the ground truth and the placed patch, per step."""
        return None

    # ------------------------------------------------------------------ geometry
    def side(self, height: int, width: int) -> int:
        """The patch's side in pixels in ``height x width`` images.

        Raises:
            ConfigError: the patch is larger than the image.
        """
        side = self.patch_size or max(2, round(math.sqrt(self.area * height * width)))  # type: ignore[operator]
        if side > min(height, width):
            what = f"patch_size={self.patch_size}" if self.patch_size else f"area={self.area}"
            raise ConfigError(
                f"Expected the patch to fit the image, but {what} gives a side of {side} px "
                f"for images of {height}x{width}",
                hint="choose a smaller area or patch_size",
            )
        return side

    @property
    def _bounds(self) -> tuple[float, float]:
        return PRINTABLE_RANGE if self.printable else (0.0, 1.0)

    def _scene(
        self, images: Tensor, labels: Tensor, patch: Tensor, rng: RandomSource
    ) -> tuple[Tensor, Tensor, Tensor, _eot.Transforms]:
        """The scenes with ``patch`` placed, its coverage, its corners and the draws."""
        height, width = images.shape[-2:]
        free = labels == self.free_class
        anywhere = torch.ones_like(free)
        if self.placement == "anywhere":
            region, clip = anywhere, None
        else:
            empty = ~free.flatten(1).any(dim=1)
            fallback = empty[:, None, None] & (self.no_free_space == "anywhere")
            region = torch.where(fallback, anywhere, free)
            clip = region
        draws = _eot.sample(region, self.ranges, rng, images.dtype)
        noise = rng.normal_(torch.empty_like(images)) if self.ranges.noise > 0 else None
        side = self.side(height, width)
        quad = _eot.corners(draws, side, (height, width), self.ranges)
        scenes, coverage = _eot.place(
            images, patch, draws, quad, self.ranges, clip=clip, noise=noise
        )
        return scenes, coverage, quad, draws

    # ------------------------------------------------------------------ fitting
    def _init_state(self, images: Tensor, rng: RandomSource) -> dict[str, Tensor]:
        side = self.side(images.shape[-2], images.shape[-1])
        low, high = self._bounds
        patch = rng.uniform_(torch.empty(1, 3, side, side, dtype=images.dtype), low, high)
        self._moments = None
        self.fit_skipped = 0
        return {PERTURBATION: patch[0].to(images.device)}

    def _goal_labels(self, labels: Tensor, coverage: Tensor, quad: Tensor) -> Tensor:
        """The labels the loss uses: ground truth (untargeted) or the goal's target."""
        ignore = self.ignore_index
        covered = coverage[:, 0] > 0.5
        if self.target is None:
            if self.placement == "anywhere":
                return labels.masked_fill(covered, ignore)
            return labels.clone()
        near = _eot.loss_region(quad, (labels.shape[-2], labels.shape[-1]), self.reach)
        near = torch.ones_like(covered) if near is None else near
        free = labels == self.free_class
        labelled = labels != ignore
        if self.target == "obstacle-to-free":
            where, fill = near & labelled & ~free & ~covered, self.free_class
        else:
            where, fill = (near & free) | covered, 1 if self.free_class == 0 else 0
        return torch.full_like(labels, ignore).masked_fill_(where, fill)

    def _objective(self, logits: Tensor, goal: Tensor, patch: Tensor) -> Tensor:
        """What the fit minimises: -CE (untargeted) or CE to the target, plus penalties."""
        per_pixel = nn.functional.cross_entropy(
            logits, goal, ignore_index=self.ignore_index, reduction="none"
        )
        count = (goal != self.ignore_index).sum().clamp(min=1)
        loss = per_pixel.sum() / count
        objective = loss if self.targeted else -loss
        if self.nps > 0:
            objective = objective + self.nps * non_printability(patch)
        if self.tv > 0:
            objective = objective + self.tv * total_variation(patch)
        return objective

    def _fit_step(
        self, forward: CheckedForward, images: Tensor, labels: Tensor, step: int, rng: RandomSource
    ) -> None:
        state = self.state
        if state is None:  # set by fit before the first step
            return
        patch = state[PERTURBATION].detach().clone().requires_grad_(True)
        scenes, coverage, quad, draws = self._scene(images, labels, patch, rng)
        self.fit_skipped += int((~draws.valid).sum())
        goal = self._goal_labels(labels, coverage.detach(), quad.detach())
        goal[~draws.valid] = self.ignore_index  # a skipped image has nothing to learn from
        objective = self._objective(forward(scenes), goal, patch)
        (grad,) = torch.autograd.grad(objective, patch)
        with torch.no_grad():
            state[PERTURBATION] = self._descend(patch.detach(), grad, step)

    def _descend(self, patch: Tensor, grad: Tensor, step: int) -> Tensor:
        """One optimiser step down ``grad``, then the colours clamped into range."""
        if self.optimizer == "sign":
            update = grad.sign()
        else:
            if self._moments is None or step == 1:
                self._moments = (torch.zeros_like(grad), torch.zeros_like(grad))
            first, second = self._moments
            beta1, beta2 = _ADAM_BETAS
            first.mul_(beta1).add_(grad, alpha=1 - beta1)
            second.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            correction1, correction2 = 1 - beta1**step, 1 - beta2**step
            update = (first / correction1) / ((second / correction2).sqrt() + 1e-8)
        low, high = self._bounds
        return (patch - self.lr * update).clamp_(low, high)

    # ------------------------------------------------------------------ applying
    def _apply(self, images: Tensor, labels: Tensor, rng: RandomSource) -> Tensor:
        patch = self.require_state("apply")[PERTURBATION].to(images)
        scenes, coverage, _, draws = self._scene(images, labels, patch, rng)
        self.skipped += int((~draws.valid).sum())
        self._seen[0] += float(coverage.sum()) / (images.shape[-2] * images.shape[-1])
        self._seen[1] += int(draws.valid.sum())
        return scenes

    @property
    def mean_coverage(self) -> float:
        """The mean fraction of an image the placed patch covered, over every image it was
        placed on by :meth:`__call__` / :meth:`place` (NaN before any): what ``area`` came
        to under the perspective, the scale and the clipping to the free space."""
        covered, placed = self._seen
        return covered / placed if placed else float("nan")

    def place(self, images: Tensor, labels: Tensor, *, seed: int | None = None) -> Tensor:
        """The scenes with the fitted patch placed (for a gallery), without a model.

        Args:
            images: ``[B, 3, H, W]`` in [0, 1].
            labels: ``[B, H, W]`` ground truth (where the free space is).
            seed: the seed of the placements (default: the attack's).

        Returns:
            ``[B, 3, H, W]`` detached, like ``images``.

        Raises:
            ConfigError: not fitted, or bad images or labels.
        """
        self.require_state("place the patch")
        check_attack_images(images)
        labels = check_labels(labels, images)
        rng = RandomSource(self.seed if seed is None else seed, None, images.device)
        with torch.no_grad():
            return self._apply(images.detach(), labels, rng).detach()

    def save_patch(self, path: str | os.PathLike[str]) -> Path:
        """Write the patch as printed: an 8-bit RGB PNG of its own resolution.

        Returns:
            ``path``.

        Raises:
            ConfigError: not fitted.
        """
        from PIL import Image

        patch = self.require_state(f"save the patch to {path}")[PERTURBATION]
        pixels = (patch.detach().cpu().float().clamp(0, 1) * 255).round().to(torch.uint8)
        picture = Image.fromarray(pixels.permute(1, 2, 0).numpy(), mode="RGB")
        return atomic_write(path, lambda tmp: picture.save(tmp, format="PNG"))
