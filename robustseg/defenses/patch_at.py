"""``patch-at``: adversarial training against a universal floor patch placed under EOT.

The defense keeps one universal adversarial patch (a :class:`~robustseg.attacks.patch.Patch`
attack) and trains the model against it, in the manner of universal adversarial training
(Shafahi et al. 2020, "Universal Adversarial Training"): on every training batch the patch
first takes ``patch_steps`` EOT optimisation steps against the current model (in eval mode,
the model's parameters frozen, so no parameter ``.grad`` is written), then it is placed on
every image of the batch with a fresh EOT draw (position on the free space, scale, rotation,
perspective, photometric changes) and the model is trained on the patched scenes, in train
mode. The patch tracks the model over the run; each patch step costs one eval-mode forward,
one backward to the patch and one EOT placement.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from robustseg._precision import amp_context
from robustseg.attacks.creation import create_attack
from robustseg.attacks.fitted import PERTURBATION
from robustseg.attacks.forward import CheckedForward, attack_guard
from robustseg.attacks.patch import Patch
from robustseg.defenses.base import Defense
from robustseg.errors import ConfigError
from robustseg.registry import DEFENSES
from robustseg.seeding import RandomSource, derive_seed
from robustseg.validation import check_float, check_int, unknown_choice

__all__ = ["GOALS", "PatchAdversarialTraining"]

#: The goals of the training patch (``"untargeted"``: maximise the scene's cross-entropy).
GOALS = ("untargeted", "obstacle-to-free", "free-to-obstacle")
# Sub-streams of the patch attack's seed: the patch updates' EOT draws, the placements.
_UPDATE_STREAM, _PLACE_STREAM = 1, 2
_Ids = Sequence[int] | Tensor | None


def _patch_attack(
    attack: Patch | Mapping[str, Any] | str | None,
    area: float | None,
    goal: str,
    extra: dict[str, Any],
    ignore_index: int,
) -> Patch:
    """The training patch attack from the defense's arguments (see the class docstring)."""
    if isinstance(attack, Patch):
        if area is not None or goal != "untargeted" or extra:
            raise ConfigError(
                "Expected `area`, `goal` and patch arguments only without a Patch object as "
                f"`attack`, but got {sorted(['area'] * (area is not None) + [*extra])} and "
                f"goal={goal!r}",
                hint="configure the Patch object itself, or pass attack as a dict",
            )
        return attack
    spec: dict[str, Any] = {"name": Patch.name} if attack is None else {}
    if isinstance(attack, str):
        spec = {"name": attack}
    elif isinstance(attack, Mapping):
        spec = dict(attack)
    elif attack is not None:
        raise ConfigError(
            "Expected argument `attack` of 'patch-at' to be a 'patch' attack, its name, a dict "
            f"or None, but got {type(attack).__name__}"
        )
    if spec.get("name") != Patch.name:
        raise ConfigError(
            f"Expected the training attack of 'patch-at' to be 'patch', but got "
            f"{spec.get('name')!r}",
            hint="give attack='patch' (CLI: --attack patch) or the patch's arguments to the "
            "defense (--defense-arg area=0.1); at / mixed-at train against L-p attacks",
        )
    clash = sorted(set(extra) & set(spec))
    clash += ["area"] if area is not None and {"area", "patch_size"} & set(spec) else []
    clash += ["goal"] if goal != "untargeted" and "target" in spec else []
    if clash:
        raise ConfigError(f"Got {clash} both as defense arguments and in `attack`: give each once")
    spec.update(extra)
    if area is not None:
        spec["area"] = area
    if goal != "untargeted":
        spec["target"] = goal
    spec.setdefault("ignore_index", ignore_index)
    created = create_attack(spec)
    if not isinstance(created, Patch):  # a plugin registered over the name
        raise ConfigError(f"Expected 'patch' to create a Patch, but got {type(created).__name__}")
    return created


def _ids(sample_ids: _Ids, batch: int) -> list[int] | None:
    if sample_ids is None:
        return None
    ids = [int(i) for i in (sample_ids.tolist() if isinstance(sample_ids, Tensor) else sample_ids)]
    if len(ids) != batch:
        raise ConfigError(f"Expected {batch} `sample_ids`, one per image, but got {len(ids)}")
    return ids


@DEFENSES.register(
    "patch-at",
    description="Adversarial training against a universal floor patch under EOT "
    "(universal AT, Shafahi et al. 2020); needs kornia.",
)
class PatchAdversarialTraining(Defense):
    """Adversarial training against a universal patch, updated with the model.

    ``L = w * CE(f(x), y) + (1 - w) * CE(f(P(x, p)), y)`` where ``P`` places the current
    patch ``p`` on each image with a fresh EOT draw and ``p`` took ``patch_steps`` steps of
    the ``patch`` attack's objective (its goal) against the current model on this batch
    just before. The labels of the patched scene are the ground truth: a patch laid on the
    free space is floor (with ``placement="anywhere"`` the covered pixels are ignored).

    Randomness: the initial patch is drawn from the patch attack's ``seed``; the update and
    placement draws from sub-streams of it, per image by ``sample_ids`` (the engine passes
    ``epoch * len(dataset) + index``), so a run is a function of the seed and the batches.

    Limitation: the engine checkpoints the model and optimiser, not the defense, so a
    resumed run (and each process of a distributed run) starts from a fresh patch, drawn
    from the same seed, which then re-adapts to the model.

    Args:
        clean_weight: ``w`` in [0, 1] (default 0: the patched loss only, whose scenes are
            mostly clean pixels already). With ``w > 0`` a clean forward is added.
        patch_steps: patch optimisation steps per training batch (default 1), each one
            eval-mode forward and one backward to the patch.
        area: the patch's area as a fraction of the image, in (0, 1) (``None``: the patch
            attack's, 0.05).
        goal: ``"untargeted"``, ``"obstacle-to-free"`` or ``"free-to-obstacle"``: what the
            patch is optimised for.
        attack: the patch attack: a :class:`~robustseg.attacks.patch.Patch`, ``"patch"``,
            a dict ``{"name": "patch", **params}`` or ``None`` (the defaults).
        ignore_index: label of unlabeled pixels (also the patch attack's, unless set).
        **patch_kwargs: further arguments of the patch attack: the EOT ranges (``scale``,
            ``rotation``, ``perspective``, ``brightness`` ...), ``lr``, ``optimizer``,
            ``placement``, ``printable``, ``seed`` ...

    Raises:
        ConfigError: an invalid argument, naming it; an argument given twice; an attack
            that is not a patch.
        MissingDependencyError: kornia is not installed.

    Example:
        >>> from robustseg import DEFENSES
        >>> defense = DEFENSES.create("patch-at", area=0.02, goal="obstacle-to-free")
        >>> defense.describe()["attack"]["area"], defense.describe()["goal"]
        (0.02, 'obstacle-to-free')
    """

    name = "patch-at"

    def __init__(
        self,
        *,
        clean_weight: float = 0.0,
        patch_steps: int = 1,
        area: float | None = None,
        goal: str = "untargeted",
        attack: Patch | Mapping[str, Any] | str | None = None,
        ignore_index: int = 255,
        **patch_kwargs: Any,
    ) -> None:
        self.clean_weight = check_float("clean_weight", clean_weight, low=0.0, high=1.0)
        self.patch_steps = check_int("patch_steps", patch_steps, minimum=0)
        if not isinstance(goal, str) or goal not in GOALS:
            raise unknown_choice("`goal`", str(goal), GOALS)
        ignore = check_int("ignore_index", ignore_index)
        self.patch_attack = _patch_attack(attack, area, goal, patch_kwargs, ignore)
        super().__init__(attack=self.patch_attack, ignore_index=ignore)
        #: Patch optimisation steps taken so far (the Adam step count of the patch).
        self.updates = 0
        self._labels: Tensor | None = None

    def params(self) -> dict[str, Any]:
        """``clean_weight``, ``patch_steps``, ``area``, ``goal`` and ``ignore_index``
        (the patch attack's full description is under ``"attack"``)."""
        target = self.patch_attack.target
        return {
            "clean_weight": self.clean_weight,
            "patch_steps": self.patch_steps,
            "area": self.patch_attack.area,
            "goal": target if isinstance(target, str) else "untargeted",
            **super().params(),
        }

    @property
    def patch(self) -> Tensor | None:
        """The current patch ``[3, s, s]`` in [0, 1] (``None`` before the first batch)."""
        return self.patch_attack.perturbation

    def reset(self) -> None:
        """Forget the patch: the next batch draws it afresh from the seed."""
        self.patch_attack.state = None
        self.updates = 0

    # ------------------------------------------------------------------ the patch
    def _rng(self, stream: int, ids: list[int] | None, device: torch.device) -> RandomSource:
        seed = derive_seed(self.patch_attack.seed, stream)
        if ids is None:  # one generator per batch, still new for every update
            seed = derive_seed(seed, self.updates)
        return RandomSource(seed, ids, device)

    def _update(
        self, model: nn.Module, images: Tensor, labels: Tensor, ids: list[int] | None
    ) -> None:
        """``patch_steps`` optimisation steps of the patch on this batch (model frozen)."""
        attack = self.patch_attack
        if attack.state is None:
            init = RandomSource(attack.seed, None, images.device)
            attack.state = attack._init_state(images, init)
        side = attack.side(images.shape[-2], images.shape[-1])
        have = attack.state[PERTURBATION].shape[-1]
        if side != have:
            raise ConfigError(
                f"Expected training images of one size for 'patch-at', but images of "
                f"{images.shape[-2]}x{images.shape[-1]} give a patch side of {side} px where "
                f"the patch has {have} px",
                hint="train on images (crops) of one size, or give the side as patch_size",
            )
        if self.patch_steps == 0:
            return
        with attack_guard(model), torch.inference_mode(False), torch.enable_grad():
            forward = CheckedForward(model, {"labels": labels}, ignore_index=self.ignore_index)
            with amp_context(attack.amp, images.device):
                for _ in range(self.patch_steps):
                    rng = self._rng(_UPDATE_STREAM, ids, images.device)
                    self.updates += 1
                    attack._fit_step(forward, images, labels, self.updates, rng)

    def adversarial(
        self, model: nn.Module, images: Tensor, labels: Tensor, *, sample_ids: _Ids = None
    ) -> Tensor:
        """The batch with the patch placed (one fresh EOT draw per image), after the patch's
        update against ``model`` in eval mode; detached.

        Raises:
            ConfigError: bad ``sample_ids``; training images whose size changes the patch's.
        """
        ids = _ids(sample_ids, images.shape[0])
        attack = self.patch_attack
        with self.eval_mode(model):
            self._update(model, images.detach(), labels, ids)
        patch = attack.require_state("place the patch")[PERTURBATION].to(images)
        with torch.no_grad():
            rng = self._rng(_PLACE_STREAM, ids, images.device)
            scenes, coverage, _, _ = attack._scene(images.detach(), labels, patch, rng)
        covered = coverage[:, 0] > 0.5
        self._labels = labels
        if attack.placement == "anywhere":
            self._labels = labels.masked_fill(covered, self.ignore_index)
        return scenes.detach()

    def objective(
        self,
        model: nn.Module,
        images: Tensor,
        labels: Tensor,
        adv: Tensor,
        *,
        sample_ids: _Ids = None,
    ) -> dict[str, Tensor]:
        """``w CE(clean) + (1-w) CE(patched)``; logs ``ce_adv``, ``total`` and, with
        ``w > 0``, ``ce_clean``."""
        patched_labels = labels if self._labels is None else self._labels
        self._labels = None
        ce_adv = self.ce(model(adv), patched_labels)
        if self.clean_weight == 0:
            return {"ce_adv": ce_adv, "total": ce_adv}
        ce_clean = self.ce(model(images), labels)
        total = self.clean_weight * ce_clean + (1.0 - self.clean_weight) * ce_adv
        return {"ce_clean": ce_clean, "ce_adv": ce_adv, "total": total}
