"""The Segmentation Ensemble Attack (Croce, Singh & Hein 2024): ``sea``."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from robustseg.attacks.apgd import check_best, check_class_weights, resolve_track_loss, run_apgd
from robustseg.attacks.base import Attack
from robustseg.attacks.forward import CheckedForward
from robustseg.attacks.pgd import resolve_loss
from robustseg.attacks.sea_selection import dataset_level_worst, per_image_worst
from robustseg.attacks.steps import Forward, per_image_score, project_, random_start
from robustseg.errors import ConfigError
from robustseg.metrics import per_image_confusion
from robustseg.registry import ATTACKS
from robustseg.seeding import RandomSource
from robustseg.validation import check_bool, check_int

__all__ = [
    "SEA",
    "SEA_LOSSES",
    "SEA_SCHEDULE",
    "check_schedule",
    "dataset_level_worst",
    "per_image_worst",
    "stage_steps",
]

#: The losses of SEA, in the authors' order.
SEA_LOSSES = ("balanced-masked-ce", "masked-ce", "js")
#: The progressive radius: (radius in units of eps, fraction of the iterations) per stage.
SEA_SCHEDULE = ((2.0, 0.3), (1.5, 0.3), (1.0, 0.4))

Schedule = tuple[tuple[float, float], ...]


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def check_schedule(schedule: Any) -> Schedule:
    """A radius schedule as a tuple of ``(radius factor, fraction)`` pairs.

    Raises:
        ConfigError: not a non-empty list of pairs of numbers, a factor <= 0, a fraction
            not in (0, 1], fractions that do not sum to 1, or a last factor other than 1
            (the result must lie in the eps ball).
    """
    pairs = list(schedule) if isinstance(schedule, (list, tuple)) else []
    if not pairs or not all(
        isinstance(p, (list, tuple)) and len(p) == 2 and all(_number(v) for v in p) for p in pairs
    ):
        raise ConfigError(
            "Expected argument `schedule` to be a list of [radius factor, fraction] pairs, "
            f"but got {schedule!r}",
            hint="e.g. [[2.0, 0.3], [1.5, 0.3], [1.0, 0.4]]: 2 eps for 30 % of the iterations ...",
        )
    out = tuple((float(f), float(p)) for f, p in pairs)
    if any(f <= 0 for f, _ in out) or any(not 0 < p <= 1 for _, p in out):
        raise ConfigError(
            f"Expected `schedule` factors > 0 and fractions in (0, 1], but got {schedule!r}"
        )
    if abs(sum(p for _, p in out) - 1.0) > 1e-6:
        raise ConfigError(
            "Expected the fractions of `schedule` to sum to 1, but they sum to "
            f"{sum(p for _, p in out):g}"
        )
    if out[-1][0] != 1.0:
        raise ConfigError(
            f"Expected `schedule` to end at eps (factor 1.0), but it ends at {out[-1][0]:g} eps",
            hint="the last stage's radius is the threat model's: the result must lie in it",
        )
    return out


def stage_steps(steps: int, schedule: Schedule) -> list[int]:
    """The iterations of each stage: the fractions of ``steps`` rounded, the last taking
    the rest.

    Raises:
        ConfigError: a stage with fewer than 1 iteration.

    Example:
        >>> stage_steps(300, SEA_SCHEDULE)
        [90, 90, 120]
    """
    counts = [round(fraction * steps) for _, fraction in schedule[:-1]]
    counts.append(steps - sum(counts))
    if min(counts) < 1:
        raise ConfigError(
            f"Expected every stage of `schedule` to get at least 1 of the {steps} iterations, "
            f"but they get {counts}",
            hint=f"use steps >= {len(schedule)} or fewer stages",
        )
    return counts


@ATTACKS.register(
    "sea", description="SEA (Croce et al. 2024): APGD with 3 losses, shrinking radius, worst case."
)
class SEA(Attack):
    """The Segmentation Ensemble Attack (Croce, Singh & Hein, "Towards Reliable
    Evaluation and Fast Training of Robust Semantic Segmentation Models", ECCV 2024).

    Norm: L-inf (default) or L2. For each loss of ``losses`` (``balanced-masked-ce``,
    ``masked-ce``, ``js``), one APGD run (:func:`~robustseg.attacks.apgd.run_apgd`) with
    a progressive radius: ``schedule`` gives the stages, by default 2 eps for 30 % of
    the ``steps``, 1.5 eps for 30 % and eps for 40 %; the first stage starts at a random
    point of its ball, each later one at the previous stage's result projected into its
    smaller ball, so the result lies in the eps ball. As the authors, the step size and
    the best point follow the CE (``track_loss``) and an image stops early once all its
    pixels are fooled. The attack returns, per image, the worst of the runs: the lowest
    per-image mIoU (as the bench's worst-case row; first run of equals; targeted: the
    most pixels at their target). :meth:`runs` gives every run's images, for SEA's
    dataset-level worst case (:func:`dataset_level_worst`).

    Defaults: ``eps = 0.01`` (pixel space), ``steps = 300`` per loss (900 iterations in
    all), ``schedule = [[2, 0.3], [1.5, 0.3], [1, 0.4]]``, random start, early stop.

    Args:
        steps: iterations per loss (>= 1 per stage).
        losses: the losses, :data:`~robustseg.attacks.losses.LOSSES` names or callables.
        schedule: ``[radius factor, fraction]`` pairs; fractions sum to 1, the last
            factor is 1 (see :func:`check_schedule`).
        random_start: start the first stage from a random point of its ball.
        early_stop: let an image leave a stage once every valid pixel is fooled.
        track_loss: the loss that steers APGD's step size (``None``: each run's own).
        class_weights, best: as for :class:`~robustseg.attacks.apgd.APGD` (``best``:
            how each stage keeps an image's result, lowest per-image mIoU by default).
        **common: ``eps``, ``norm``, ``seed`` ... (:class:`~robustseg.attacks.Attack`).

    Raises:
        ConfigError: an invalid argument (a schedule that does not end at eps, a stage
            without iterations, an unknown loss ...), naming it.

    Example:
        >>> from robustseg import ATTACKS
        >>> attack = ATTACKS.create("sea", eps=0.01, steps=30)
        >>> attack.describe()["losses"]
        ['balanced-masked-ce', 'masked-ce', 'js']
    """

    name = "sea"
    iteration_argument = "steps"
    strength_rank = 6
    strong_min_classes = 1
    takes_strong_steps = True

    def __init__(
        self,
        *,
        steps: int = 300,
        losses: Sequence[str | Callable[..., Tensor]] = SEA_LOSSES,
        schedule: Sequence[Sequence[float]] = SEA_SCHEDULE,
        random_start: bool = True,
        early_stop: bool = True,
        track_loss: str | Callable[..., Tensor] | None = "ce",
        class_weights: Sequence[float] | None = None,
        best: str = "miou",
        **common: Any,
    ) -> None:
        super().__init__(**common)
        self.best = check_best(best)
        self.steps = check_int("steps", steps, minimum=1)
        self.loss_fns = _check_losses(losses)
        self.schedule = check_schedule(schedule)
        self.stage_steps = stage_steps(self.steps, self.schedule)
        self.random_start = check_bool("random_start", random_start)
        self.early_stop = check_bool("early_stop", early_stop)
        self.track_fn, self.track_loss = resolve_track_loss(track_loss)
        self.class_weights = check_class_weights(class_weights, list(self.loss_fns.values()))
        self._last_runs: dict[str, Tensor] | None = None

    @classmethod
    def iterations_per_image(cls, args: Mapping[str, Any]) -> int | None:
        """``steps`` per loss times the number of ``losses`` (900 by default).

        Example:
            >>> SEA.iterations_per_image({})
            900
            >>> SEA.iterations_per_image({"steps": 3, "losses": ["js"]})
            3
        """
        steps = super().iterations_per_image(args)
        losses = args.get("losses", SEA_LOSSES)
        count = len(losses) if isinstance(losses, (list, tuple)) else 1
        return None if steps is None else steps * count

    def _parameters(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "losses": list(self.loss_fns),
            "schedule": [list(stage) for stage in self.schedule],
            "random_start": self.random_start,
            "early_stop": self.early_stop,
            "track_loss": self.track_loss,
            "class_weights": None if self.class_weights is None else list(self.class_weights),
            "best": self.best,
        }

    def runs(
        self,
        model: nn.Module,
        images: Tensor,
        labels: Tensor,
        *,
        target_mask: Tensor | None = None,
        sample_ids: Sequence[int] | Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Every run's adversarial images, by loss name (as :meth:`__call__` makes them).

        Args:
            model: the attacked model.
            images: ``[B, 3, H, W]`` float32 or float64 in [0, 1].
            labels: ``[B, H, W]`` class indices or ``ignore_index``.
            target_mask: the target of a targeted attack (see :meth:`__call__`).
            sample_ids: one int per image (see :meth:`__call__`).

        Returns:
            ``{loss name: adversarial images}``, each like ``images`` and in the eps ball.

        Raises:
            ConfigError, AttackError: as :meth:`__call__`.
        """
        self._last_runs = None
        try:
            worst = self(model, images, labels, target_mask=target_mask, sample_ids=sample_ids)
            runs = self._last_runs
        finally:
            self._last_runs = None
        if runs is None:  # nothing to attack (eps 0, no valid pixel): the images, unchanged
            return {name: worst.clone() for name in self.loss_fns}
        return runs

    def _staged(
        self,
        forward: Forward,
        loss_fn: Callable[..., Tensor],
        images: Tensor,
        labels: Tensor,
        rng: RandomSource,
    ) -> Tensor:
        """One loss's run: APGD over the stages of the radius schedule."""
        first = self.schedule[0][0] * self.eps
        x = random_start(images, first, self.norm, rng) if self.random_start else images.clone()
        options = {} if self.class_weights is None else {"class_weights": self.class_weights}
        for (factor, _), steps in zip(self.schedule, self.stage_steps, strict=True):
            radius = factor * self.eps
            project_(x, images, radius, self.norm)  # into this stage's (smaller) ball
            x = run_apgd(
                forward, loss_fn, images, labels, x,
                eps=radius, norm=self.norm, steps=steps,
                ignore_index=self.ignore_index, targeted=self.targeted,
                early_stop=self.early_stop, track_fn=self.track_fn, loss_options=options,
                best=self.best,
            ).adv  # fmt: skip
        return x

    def _perturb(
        self, forward: CheckedForward, images: Tensor, labels: Tensor, rng: RandomSource
    ) -> Tensor:
        runs = {
            name: self._staged(forward, fn, images, labels, rng).detach()
            for name, fn in self.loss_fns.items()
        }
        self._last_runs = runs
        stacked = torch.stack(list(runs.values()))  # [R, B, 3, H, W]
        with torch.no_grad():
            choice = self._worst(forward, stacked, labels)
        return stacked[choice, torch.arange(images.shape[0], device=images.device)]

    def _worst(self, forward: Forward, stacked: Tensor, labels: Tensor) -> Tensor:
        """Per image, the index of its worst run."""
        logits = [forward(adv) for adv in stacked]
        if self.targeted:
            scores = [
                per_image_score(z, labels, ignore_index=self.ignore_index, targeted=True)
                for z in logits
            ]
            return torch.stack(scores).argmax(dim=0)
        confusions = [per_image_confusion(z, labels, z.shape[1], self.ignore_index) for z in logits]
        return per_image_worst(torch.stack(confusions)).to(stacked.device)


def _check_losses(losses: Any) -> dict[str, Callable[..., Tensor]]:
    """The losses by name, in order; unknown names raise with a suggestion."""
    items = list(losses) if isinstance(losses, (list, tuple)) else [losses]
    if not items or losses is None:
        raise ConfigError(
            f"Expected argument `losses` to be a non-empty list of loss names, but got {losses!r}",
            hint=f"SEA's own: {', '.join(SEA_LOSSES)}",
        )
    out: dict[str, Callable[..., Tensor]] = {}
    for item in items:
        fn, name = resolve_loss(item)
        if name in out:
            raise ConfigError(f"Expected distinct `losses`, but '{name}' is given twice")
        out[name] = fn
    return out
