"""Auto-PGD (Croce & Hein 2020) for dense outputs: ``apgd``, and its run, :func:`run_apgd`."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from robustseg.attacks.base import Attack
from robustseg.attacks.forward import CheckedForward
from robustseg.attacks.pgd import resolve_loss
from robustseg.attacks.steps import (
    Forward,
    declares,
    direction_,
    loss_arguments,
    per_image_loss,
    per_image_loss_gradient,
    per_image_score,
    project_,
    random_start,
    wants_clean_logits,
)
from robustseg.errors import ConfigError
from robustseg.metrics import per_image_confusion, per_image_miou, predicted_labels
from robustseg.registry import ATTACKS
from robustseg.seeding import RandomSource
from robustseg.validation import check_bool, check_int, unknown_choice

#: How the best iterate of an image is chosen (see :func:`run_apgd`).
BEST_CRITERIA = ("miou", "accuracy")

__all__ = [
    "APGD",
    "BEST_CRITERIA",
    "APGDRun",
    "check_best",
    "check_class_weights",
    "checkpoints",
    "resolve_track_loss",
    "run_apgd",
]

#: The momentum of the step (``alpha`` in Croce & Hein's notation).
MOMENTUM = 0.75
#: The first step size, in units of the radius.
INITIAL_STEP = 2.0
#: A checkpoint halves the step when fewer than this fraction of its steps raised the loss.
RHO = 0.75

LossFn = Callable[..., Tensor]


def checkpoints(steps: int) -> list[int]:
    """The iterations after which APGD checks its progress, for a run of ``steps``.

    ``w_j = ceil(p_j * steps)`` with ``p_0 = 0``, ``p_1 = 0.22`` and
    ``p_{j+1} = p_j + max(p_j - p_{j-1} - 0.03, 0.06)``, keeping the distinct ones in
    ``(0, steps)`` (a check after the last iteration would change nothing).

    Example:
        >>> checkpoints(100)
        [22, 41, 57, 70, 80, 87, 93, 99]
    """
    points: list[int] = []
    previous, current = 0.0, 0.22
    while current < 1.0:
        point = math.ceil(round(current * steps, 9))
        if 0 < point < steps and (not points or point > points[-1]):
            points.append(point)
        previous, current = current, current + max(current - previous - 0.03, 0.06)
    return points


@dataclass
class APGDRun:
    """The result of :func:`run_apgd`, per image of the batch.

    Attributes:
        adv: the best iterate (by ``best``: lowest per-image mIoU or most pixels fooled),
            ties broken by the higher loss.
        score: its score, higher is better: ``1 - mIoU`` or the fraction of valid pixels
            fooled (targeted: at their target); 1 when every valid pixel is fooled.
        loss: its (tracked) loss.
        step_size: the step size at the end of the run.
        halvings: how many times the step size was halved.
        iterations: how many iterations the image took part in (fewer with early stop).
    """

    adv: Tensor
    score: Tensor
    loss: Tensor
    step_size: Tensor
    halvings: Tensor
    iterations: Tensor


@dataclass
class _Setup:
    """What every iteration of a run needs besides its state."""

    forward: Forward
    loss_fn: LossFn
    track_fn: LossFn | None
    loss_args: dict[str, Any]
    eps: float
    norm: str
    steps: int
    best: str = "miou"


_OUTPUTS = {"best_x": "adv", "best_score": "score", "best_loss": "loss"}
_OUTPUTS.update(eta="step_size", halvings="halvings", iterations="iterations")


def _evaluate(
    setup: _Setup, state: dict[str, Tensor], step: int, backward: bool
) -> tuple[Tensor, Tensor | None, Tensor]:
    """(tracked loss [B], gradient of the attack loss, score [B]) at ``state["x"]``."""
    args = dict(setup.loss_args, step=min(step, setup.steps))
    clean = state.get("clean")
    extra = {} if clean is None else {"clean_logits": clean}
    labels = state["labels"]
    fn = setup.loss_fn
    own = extra if wants_clean_logits(fn) else {}
    values, grad, logits = per_image_loss_gradient(
        setup.forward, fn, state["x"], labels, backward=backward, **args, **own
    )
    if setup.track_fn is not None:
        own = extra if wants_clean_logits(setup.track_fn) else {}
        track_args = {k: v for k, v in args.items() if k != "class_weights"}
        with torch.no_grad():
            values = per_image_loss(setup.track_fn, logits, labels, **track_args, **own)
    return values.float(), grad, _score(logits, labels, args, setup.best)


def _score(logits: Tensor, labels: Tensor, args: dict[str, Any], best: str) -> Tensor:
    """How well the attack did per image, higher is better, 1 when every pixel is fooled.

    ``"miou"`` (untargeted): ``1 - `` the image's mIoU (0 for an image without labels);
    ``"accuracy"``, and every targeted attack: the fraction of pixels fooled.
    """
    ignore_index, targeted = args["ignore_index"], args["targeted"]
    if best == "accuracy" or targeted:
        return per_image_score(logits, labels, ignore_index=ignore_index, targeted=targeted)
    confusion = per_image_confusion(predicted_labels(logits), labels, logits.shape[1], ignore_index)
    return (1.0 - per_image_miou(confusion)).nan_to_num_(nan=0.0).float()


def _initial_state(
    setup: _Setup, images: Tensor, labels: Tensor, start: Tensor, clean: Tensor | None
) -> dict[str, Tensor]:
    batch = images.shape[0]
    state = {"rows": torch.arange(batch, device=images.device), "images": images}
    state.update(labels=labels, x=start.detach().clone())
    if clean is not None:
        state["clean"] = clean
    loss, grad, score = _evaluate(setup, state, 1, backward=True)
    grad = torch.zeros_like(start) if grad is None else grad  # (backward=True gives one)
    state.update(x_prev=state["x"].clone(), grad=grad, loss=loss)
    state.update(x_max=state["x"].clone(), grad_max=grad.clone(), loss_max=loss.clone())
    state.update(best_x=state["x"].clone(), best_score=score, best_loss=loss.clone())
    step = torch.full((batch,), INITIAL_STEP * setup.eps, dtype=images.dtype, device=images.device)
    zeros = torch.zeros(batch, dtype=torch.long, device=images.device)
    state.update(eta=step, increases=zeros.clone(), halvings=zeros.clone(), iterations=zeros)
    state.update(loss_max_check=loss.clone(), halved=torch.zeros_like(zeros, dtype=torch.bool))
    return state


def _step(setup: _Setup, state: dict[str, Tensor], *, momentum: bool) -> None:
    """One projected step along the gradient, then (after the first) the momentum mix."""
    with torch.no_grad():
        x, images = state["x"], state["images"]
        eta = state["eta"].view(-1, 1, 1, 1)
        z = project_(x + eta * direction_(state["grad"], setup.norm), images, setup.eps, setup.norm)
        if momentum:
            z = x + MOMENTUM * (z - x) + (1.0 - MOMENTUM) * (x - state["x_prev"])
            project_(z, images, setup.eps, setup.norm)
        state["x_prev"], state["x"] = x, z
        state["iterations"] += 1


def _record(state: dict[str, Tensor], loss: Tensor, grad: Tensor | None, score: Tensor) -> None:
    """Count the increase, keep the best point by loss and the best result by score."""
    x = state["x"]
    state["increases"] += (loss > state["loss"]).long()
    state["loss"] = loss
    improved = loss > state["loss_max"]
    state["x_max"][improved] = x[improved]
    state["loss_max"] = torch.where(improved, loss, state["loss_max"])
    if grad is not None:
        state["grad"] = grad
        state["grad_max"][improved] = grad[improved]
    best_score, best_loss = state["best_score"], state["best_loss"]
    better = (score > best_score) | ((score == best_score) & (loss > best_loss))
    state["best_x"][better] = x[better]
    state["best_score"] = torch.where(better, score, best_score)
    state["best_loss"] = torch.where(better, loss, best_loss)


def _check(state: dict[str, Tensor], interval: int) -> None:
    """At a checkpoint: halve the step and go back to the best point where progress stalled.

    Stalled: fewer than ``RHO`` of the ``interval`` steps since the last checkpoint raised
    the loss, or the step was not halved at the last checkpoint and the best loss has not
    improved since. The momentum restarts at zero from the best point.
    """
    few = state["increases"].double() < RHO * interval
    stalled = ~state["halved"] & (state["loss_max"] <= state["loss_max_check"])
    halve = few | stalled
    state["eta"] = torch.where(halve, state["eta"] / 2.0, state["eta"])
    for now, best in (("x", "x_max"), ("x_prev", "x_max"), ("grad", "grad_max")):
        state[now][halve] = state[best][halve]
    state["loss"] = torch.where(halve, state["loss_max"], state["loss"])
    state["halvings"] += halve.long()
    state["halved"] = halve
    state["loss_max_check"] = state["loss_max"].clone()
    state["increases"].zero_()


def _retire(state: dict[str, Tensor], out: APGDRun, done: Tensor) -> dict[str, Tensor]:
    """Write the results of the ``done`` images into ``out``; the state of the others."""
    rows = state["rows"][done]
    for key, field in _OUTPUTS.items():
        getattr(out, field)[rows] = state[key][done].to(getattr(out, field).dtype)
    keep = ~done
    return {key: value[keep] for key, value in state.items()}


def _empty_run(images: Tensor) -> APGDRun:
    batch = images.shape[0]
    floats = torch.zeros(batch, device=images.device)
    longs = torch.zeros(batch, dtype=torch.long, device=images.device)
    step = torch.zeros(batch, dtype=images.dtype, device=images.device)
    return APGDRun(images.clone(), floats, floats.clone(), step, longs, longs.clone())


def run_apgd(
    forward: Forward,
    loss_fn: LossFn,
    images: Tensor,
    labels: Tensor,
    start: Tensor,
    *,
    eps: float,
    norm: str,
    steps: int,
    ignore_index: int = 255,
    targeted: bool = False,
    early_stop: bool = False,
    track_fn: LossFn | None = None,
    loss_options: dict[str, Any] | None = None,
    best: str = "miou",
) -> APGDRun:
    """One APGD run (Croce & Hein 2020) from ``start``, per image.

    ``z = P(x + eta * sign(grad))`` (L2: the unit gradient) and, after the first step,
    ``x <- P(x + 0.75 (z - x) + 0.25 (x - x_prev))``; ``P`` projects onto the ``eps`` ball
    and [0, 1]. ``eta = 2 eps`` at first, halved per image at the :func:`checkpoints` where
    the loss stalled, the iterate going back to the image's best point. One forward and
    one backward per iteration (none after the last); no growth with ``steps``.

    Args:
        forward: ``forward(x) -> logits`` (a model or a checked forward).
        loss_fn: the attack loss (see :mod:`robustseg.attacks.losses`), ascended.
        images: the clean images ``[B, 3, H, W]``, detached.
        labels: ``[B, H, W]`` labels (or the target mask when ``targeted``).
        start: the start, inside the ball of radius ``eps`` of the norm ``"linf"`` / ``"l2"``.
        eps, norm, steps: the radius, the norm and the number of iterations (>= 1).
        ignore_index: the label value the loss ignores.
        targeted: passed to the loss; the score counts pixels at their target.
        early_stop: an image leaves once all its valid pixels are fooled (or it has none).
        track_fn: the loss that steers the step size (``None``: ``loss_fn``), same logits.
        loss_options: keyword arguments for losses that declare them (``class_weights``).
        best: ``"miou"`` or ``"accuracy"``, how the result is chosen (see :class:`APGDRun`).

    Returns:
        An :class:`APGDRun`.
    """
    setup = _Setup(forward, loss_fn, track_fn, {}, eps, norm, steps, best)
    clean = _set_loss_arguments(setup, images, ignore_index, targeted, loss_options or {})
    out = _empty_run(images)
    state = _initial_state(setup, images, labels, start, clean)
    marks, last = set(checkpoints(steps)), 0
    for k in range(steps):
        if early_stop and bool((done := _finished(state, ignore_index)).any()):
            state = _retire(state, out, done)  # copies the state: only when images leave
            if state["rows"].numel() == 0:
                return out
        _step(setup, state, momentum=k > 0)
        _record(state, *_evaluate(setup, state, k + 2, backward=k < steps - 1))
        if k + 1 in marks:
            _check(state, k + 1 - last)
            last = k + 1
    _retire(state, out, torch.ones_like(state["rows"], dtype=torch.bool))
    return out


def _set_loss_arguments(
    setup: _Setup, images: Tensor, ignore_index: int, targeted: bool, options: dict[str, Any]
) -> Tensor | None:
    """Fill ``setup.loss_args``; the clean logits, when a loss asks for them."""
    fns = (setup.loss_fn, setup.track_fn)
    wanted = [fn for fn in fns if fn is not None and wants_clean_logits(fn)]
    args = loss_arguments(
        setup.forward, wanted[0] if wanted else setup.loss_fn, images,
        steps=setup.steps, ignore_index=ignore_index, targeted=targeted,
    )  # fmt: skip
    clean = args.pop("clean_logits", None)
    setup.loss_args = {**args, **_declared(setup.loss_fn, options)}
    return clean


def _finished(state: dict[str, Tensor], ignore_index: int) -> Tensor:
    """Images whose valid pixels are all fooled, or that have none."""
    no_valid = ~(state["labels"] != ignore_index).flatten(1).any(dim=1)
    return (state["best_score"] >= 1.0) | no_valid


def _declared(loss_fn: LossFn, options: dict[str, Any]) -> dict[str, Any]:
    return {key: value for key, value in options.items() if declares(loss_fn, key)}


def resolve_track_loss(track_loss: Any) -> tuple[LossFn | None, str | None]:
    """The tracked loss and its name (``None, None`` for ``None``), as :func:`resolve_loss`.

    Raises:
        ConfigError: an unknown name (suggesting the closest) or a non-callable.
    """
    if track_loss is None:
        return None, None
    return resolve_loss(track_loss)


def check_best(best: Any) -> str:
    """``best`` as one of :data:`BEST_CRITERIA`.

    Raises:
        UnknownNameError: another value, suggesting the closest.
    """
    if best not in BEST_CRITERIA:
        raise unknown_choice("best-iterate criterion `best`", str(best), BEST_CRITERIA)
    return str(best)


def check_class_weights(class_weights: Any, loss_fns: Sequence[LossFn]) -> tuple[float, ...] | None:
    """``class_weights`` as a tuple of finite floats >= 0, or ``None``.

    Args:
        class_weights: ``None`` or a sequence of numbers (one per class; the length is
            checked against the model's classes by the loss, at the first call).
        loss_fns: the losses of the attack; one of them must take ``class_weights``.

    Raises:
        ConfigError: not a sequence of finite numbers >= 0, or no loss takes them.
    """
    if class_weights is None:
        return None
    values = list(class_weights) if isinstance(class_weights, (list, tuple)) else None
    if not values or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0
        for v in values
    ):
        raise ConfigError(
            "Expected argument `class_weights` to be a list of finite floats >= 0 "
            f"(one per class), but got {class_weights!r}"
        )
    if not any(declares(fn, "class_weights") for fn in loss_fns):
        raise ConfigError(
            "Got `class_weights`, but no loss of this attack takes them",
            hint="class weights are for loss='balanced-masked-ce'",
        )
    return tuple(float(v) for v in values)


@ATTACKS.register(
    "apgd", description="APGD (Croce & Hein 2020): PGD with momentum and step-size control."
)
class APGD(Attack):
    """Auto-PGD (Croce & Hein, "Reliable Evaluation of Adversarial Robustness with an
    Ensemble of Diverse Parameter-free Attacks", ICML 2020), for dense outputs.

    Norm: L-inf (default) or L2. PGD without a step size to tune: the step starts at
    ``2 eps``, a momentum of 0.75 mixes in the previous step, and at the checkpoints
    ``p_j`` (0.22, 0.41, 0.57, ... of the iterations) an image whose loss stalled (fewer
    than 75 % of the steps since the last checkpoint raised it, or no new best since an
    unchanged step) halves its step and goes back to its best point (:func:`run_apgd`).
    Everything is per image: the step sizes, the checkpoints' decisions and the result,
    the iterate with the lowest per-image mIoU (``best="miou"``, as the bench's
    worst case) or the most pixels fooled (``best="accuracy"``, as the SEA authors' code;
    targeted attacks count pixels at their target), ties broken by the higher loss. With
    ``early_stop`` an image leaves the batch once every valid pixel is fooled. With
    ``restarts > 1`` fresh random starts run again (with ``early_stop``, only for the
    images not fully fooled) and the better result per image is kept.

    Defaults: ``eps = 0.01`` (pixel space), ``steps = 100``, random start on, 1 restart,
    ``loss = "ce"``, no early stop.

    Args:
        steps: iterations per run (>= 1).
        restarts: runs from fresh random starts (>= 1), keeping the per-image best.
        random_start: start from a random point of the ball instead of the image.
        loss: a :data:`~robustseg.attacks.losses.LOSSES` name (``"ce"``, ``"masked-ce"``,
            ``"balanced-masked-ce"``, ``"js"``, ``"segpgd"``, ``"cospgd"``, ...) or a
            callable with the loss signature.
        track_loss: the loss that steers the step size and the best point (``None``: the
            attack loss; SEA uses ``"ce"``, as its authors).
        early_stop: let images leave once every valid pixel is fooled.
        class_weights: one weight per class for ``balanced-masked-ce`` (``None``: the
            inverse class frequencies of each image).
        best: ``"miou"`` or ``"accuracy"``, how an image's result is chosen.
        **common: ``eps``, ``norm`` and the other arguments of
            :class:`~robustseg.attacks.Attack`.

    Raises:
        ConfigError: an invalid argument, naming it.

    Example:
        >>> from robustseg import ATTACKS
        >>> attack = ATTACKS.create("apgd", eps=0.01, steps=20, loss="masked-ce")
        >>> attack.describe()["loss"]
        'masked-ce'
    """

    name = "apgd"
    iteration_argument = "steps"
    strength_rank = 5

    def __init__(
        self,
        *,
        steps: int = 100,
        restarts: int = 1,
        random_start: bool = True,
        loss: str | LossFn = "ce",
        track_loss: str | LossFn | None = None,
        early_stop: bool = False,
        class_weights: Sequence[float] | None = None,
        best: str = "miou",
        **common: Any,
    ) -> None:
        super().__init__(**common)
        self.best = check_best(best)
        self.steps = check_int("steps", steps, minimum=1)
        self.restarts = check_int("restarts", restarts, minimum=1)
        self.random_start = check_bool("random_start", random_start)
        self.loss_fn, self.loss = resolve_loss(loss)
        self.track_fn, self.track_loss = resolve_track_loss(track_loss)
        self.early_stop = check_bool("early_stop", early_stop)
        self.class_weights = check_class_weights(class_weights, [self.loss_fn])

    def _parameters(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "restarts": self.restarts,
            "random_start": self.random_start,
            "loss": self.loss,
            "track_loss": self.track_loss,
            "early_stop": self.early_stop,
            "class_weights": None if self.class_weights is None else list(self.class_weights),
            "best": self.best,
        }

    def _run(self, forward: Forward, images: Tensor, labels: Tensor, start: Tensor) -> APGDRun:
        options = {} if self.class_weights is None else {"class_weights": self.class_weights}
        return run_apgd(
            forward, self.loss_fn, images, labels, start,
            eps=self.eps, norm=self.norm, steps=self.steps,
            ignore_index=self.ignore_index, targeted=self.targeted,
            early_stop=self.early_stop, track_fn=self.track_fn, loss_options=options,
            best=self.best,
        )  # fmt: skip

    def _start(self, images: Tensor, rng: RandomSource) -> Tensor:
        if self.random_start:
            return random_start(images, self.eps, self.norm, rng)
        return images.clone()

    def _perturb(
        self, forward: CheckedForward, images: Tensor, labels: Tensor, rng: RandomSource
    ) -> Tensor:
        best = self._run(forward, images, labels, self._start(images, rng))
        for _ in range(self.restarts - 1):
            start = self._start(images, rng)  # drawn for every image: reproducible streams
            todo = (best.score < 1.0) | (not self.early_stop)
            if not bool(todo.any()):
                break
            rows = todo.nonzero().flatten()
            run = self._run(forward, images[rows], labels[rows], start[rows])
            better = (run.score > best.score[rows]) | (
                (run.score == best.score[rows]) & (run.loss > best.loss[rows])
            )
            won = rows[better]
            best.adv[won], best.score[won], best.loss[won] = (
                run.adv[better],
                run.score[better],
                run.loss[better],
            )
        return best.adv
