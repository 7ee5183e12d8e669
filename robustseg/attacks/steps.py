"""The step loop of gradient attacks: random starts, projected steps and restart scores.

Public and stable, for attack and defense plugins: an attack built on :func:`iterate`
takes exactly the steps of robustseg's PGD (its arithmetic mirrors torchattacks' PGD /
PGDL2 operation for operation, so that with the same start both give bit-identical
iterates), and a start drawn with :func:`random_start` from a
:class:`~robustseg.seeding.RandomSource` is reproducible per image. A plugin supplies
only its loss (see :mod:`robustseg.attacks.losses`; a loss that names ``clean_logits``
receives the model's prediction on the clean images)::

    >>> import torch
    >>> from robustseg.attacks.losses import cross_entropy_loss
    >>> from robustseg.attacks.steps import iterate, random_start
    >>> from robustseg.seeding import RandomSource
    >>> model = torch.nn.Conv2d(3, 2, 1)
    >>> images, labels = torch.rand(1, 3, 4, 4), torch.zeros(1, 4, 4, dtype=torch.long)
    >>> start = random_start(images, 0.03, "linf", RandomSource(0, None, "cpu"))
    >>> adv = iterate(model, cross_entropy_loss, images, labels, start,
    ...               eps=0.03, alpha=0.01, steps=3, norm="linf")
    >>> bool((adv - images).abs().max() <= 0.03 + 1e-6)
    True
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import torch

from robustseg.metrics import predicted_labels
from robustseg.seeding import RandomSource

__all__ = [
    "L2_DIVISION_EPS",
    "declares",
    "direction_",
    "iterate",
    "loss_arguments",
    "loss_gradient",
    "per_image_loss",
    "per_image_loss_gradient",
    "per_image_score",
    "project_",
    "random_start",
    "wants_clean_logits",
]

# torchattacks' PGDL2 default; keeps a zero gradient from dividing by zero.
L2_DIVISION_EPS = 1e-10

Forward = Callable[[torch.Tensor], torch.Tensor]


def random_start(images: torch.Tensor, eps: float, norm: str, rng: RandomSource) -> torch.Tensor:
    """A random point of the ``eps`` ball around ``images``, clipped to [0, 1].

    L-inf: uniform in the cube. L2: a random direction and a uniform radius in
    ``[0, eps]``, as torchattacks' PGDL2.

    Args:
        images: the clean images ``[B, 3, H, W]``.
        eps: the radius of the ball.
        norm: ``"linf"`` or ``"l2"``.
        rng: the random source (per image with sample ids).

    Returns:
        A new tensor like ``images``.
    """
    if norm == "linf":
        noise = rng.uniform_(torch.empty_like(images), -eps, eps)
        return noise.add_(images).clamp_(0.0, 1.0)
    batch = images.shape[0]
    delta = rng.normal_(torch.empty_like(images))
    norms = delta.view(batch, -1).norm(p=2, dim=1).view(batch, 1, 1, 1)
    radius = rng.uniform_(torch.zeros_like(norms), 0.0, 1.0)
    delta *= radius / norms * eps
    return delta.add_(images).clamp_(0.0, 1.0)


def declares(loss_fn: Callable[..., Any], name: str) -> bool:
    """Whether the attack loss ``loss_fn`` names a parameter ``name`` (``**unused`` aside)."""
    try:
        return name in inspect.signature(loss_fn).parameters
    except (TypeError, ValueError):
        return False


def wants_clean_logits(loss_fn: Callable[..., Any]) -> bool:
    """Whether the attack loss ``loss_fn`` names a ``clean_logits`` parameter."""
    return declares(loss_fn, "clean_logits")


def loss_arguments(
    forward: Forward,
    loss_fn: Callable[..., Any],
    images: torch.Tensor,
    *,
    steps: int,
    ignore_index: int,
    targeted: bool,
) -> dict[str, Any]:
    """The keyword arguments of every call of ``loss_fn`` in a run, except ``step``.

    ``steps``, ``ignore_index`` and ``targeted``, and, when the loss asks for them
    (:func:`wants_clean_logits`), ``clean_logits = forward(images)``: computed here, once,
    without gradients. A loss that does not ask costs no forward.

    Returns:
        A dict for ``loss_fn(logits, labels, step=..., **arguments)``.
    """
    arguments: dict[str, Any] = {"steps": steps, "ignore_index": ignore_index}
    arguments["targeted"] = targeted
    if wants_clean_logits(loss_fn):
        with torch.no_grad():
            arguments["clean_logits"] = forward(images).detach()
    return arguments


def loss_gradient(
    forward: Forward,
    loss_fn: Callable[..., torch.Tensor],
    x: torch.Tensor,
    labels: torch.Tensor,
    **loss_args: Any,
) -> torch.Tensor:
    """The gradient of ``loss_fn(forward(x), labels, **loss_args)`` with respect to ``x``.

    Gradients are taken with respect to ``x`` only (no parameter ``.grad`` is written),
    with autograd enabled even under ``torch.no_grad()``; the graph is freed on return.

    Args:
        forward: ``forward(x) -> logits``.
        loss_fn: an attack loss (see :mod:`robustseg.attacks.losses`).
        x: the point to differentiate at; it is set to require gradients.
        labels: ``[B, H, W]`` labels (or the target mask when targeted).
        **loss_args: ``step`` and the rest of :func:`loss_arguments`.

    Returns:
        A tensor like ``x``.
    """
    with torch.enable_grad():
        x.requires_grad_(True)
        loss = loss_fn(forward(x), labels, **loss_args)
        (grad,) = torch.autograd.grad(loss, x)
    return grad


def project_(
    adv: torch.Tensor,
    images: torch.Tensor,
    eps: float,
    norm: str,
    *,
    delta: torch.Tensor | None = None,
) -> torch.Tensor:
    """Project ``adv`` onto the ``eps`` ball around ``images`` and clip to [0, 1], in place.

    Args:
        adv: the point to project ``[B, 3, H, W]``, overwritten.
        images: the centre of the ball, like ``adv``.
        eps: the radius.
        norm: ``"linf"`` (clamp each pixel) or ``"l2"`` (shrink each image's perturbation).
        delta: a buffer like ``adv`` to reuse (allocated when ``None``).

    Returns:
        ``adv``.
    """
    delta = torch.empty_like(images) if delta is None else delta
    torch.sub(adv, images, out=delta)
    if norm == "linf":
        delta.clamp_(-eps, eps)
    else:
        batch = images.shape[0]
        delta_norms = delta.view(batch, -1).norm(p=2, dim=1)
        factor = torch.clamp_max(eps / delta_norms, 1.0)
        delta.mul_(factor.view(batch, 1, 1, 1))
    torch.add(images, delta, out=adv)
    return adv.clamp_(0.0, 1.0)


def _ascend_(adv: torch.Tensor, grad: torch.Tensor, alpha: float, norm: str) -> None:
    """One ascent step of size ``alpha`` along ``grad`` (its sign, or its L2 direction)."""
    if norm == "linf":
        adv.add_(grad.sign_(), alpha=alpha)
        return
    batch = grad.shape[0]
    grad_norms = grad.view(batch, -1).norm(p=2, dim=1) + L2_DIVISION_EPS
    grad.div_(grad_norms.view(batch, 1, 1, 1)).mul_(alpha)
    adv.add_(grad)


def iterate(
    forward: Forward,
    loss_fn: Callable[..., torch.Tensor],
    images: torch.Tensor,
    labels: torch.Tensor,
    adv: torch.Tensor,
    *,
    eps: float,
    alpha: float,
    steps: int,
    norm: str,
    ignore_index: int = 255,
    targeted: bool = False,
) -> torch.Tensor:
    """``steps`` projected gradient-ascent steps on ``loss_fn`` from ``adv`` (in place).

    Each step ascends the loss by ``alpha`` (L-inf: ``alpha * sign(grad)``; L2:
    ``alpha * grad / ||grad||_2``), then projects onto the ``eps`` ball around ``images``
    and clips to [0, 1]. One forward and one backward to the input per step; the graph
    of a step is freed before the next one (no growth with ``steps``), and the iterate,
    the perturbation and the gradient reuse their buffers. Gradients are taken with
    respect to the input only (``torch.autograd.grad``), with autograd enabled inside
    even when the caller runs under ``torch.no_grad()``.

    A loss that names ``clean_logits`` receives ``forward(images)``, computed once here
    without gradients (the reference prediction, e.g. for TRADES' KL).

    Args:
        forward: ``forward(x) -> logits [B, C, H, W]`` (a model or a checked forward).
        loss_fn: an attack loss (see :mod:`robustseg.attacks.losses`), called with
            ``step`` (1-based), ``steps``, ``ignore_index``, ``targeted`` and, when it
            asks for them, ``clean_logits``.
        images: the clean images ``[B, 3, H, W]`` in [0, 1], detached.
        labels: ``[B, H, W]`` labels (or the target mask when ``targeted``).
        adv: the start, inside the ball; updated in place and returned.
        eps: the radius of the ball.
        alpha: the step size.
        steps: the number of steps.
        norm: ``"linf"`` or ``"l2"``.
        ignore_index: the label value the loss ignores.
        targeted: passed to the loss (targeted losses are negated).

    Returns:
        ``adv``, detached, after the last step.
    """
    loss_args = loss_arguments(
        forward, loss_fn, images, steps=steps, ignore_index=ignore_index, targeted=targeted
    )
    delta = torch.empty_like(images)
    for step in range(1, steps + 1):
        grad = loss_gradient(forward, loss_fn, adv, labels, step=step, **loss_args)
        with torch.no_grad():
            _ascend_(adv, grad, alpha, norm)
            project_(adv, images, eps, norm, delta=delta)
        del grad
    adv.requires_grad_(False)
    return adv


def per_image_loss(
    loss_fn: Callable[..., torch.Tensor],
    logits: torch.Tensor,
    labels: torch.Tensor,
    **loss_args: Any,
) -> torch.Tensor:
    """The loss of each image: ``[B]``, the mean over its valid pixels for built-in losses.

    A loss that declares ``reduction`` is called once with ``reduction="none"`` and its
    per-pixel map is averaged over each image's valid pixels (an image without any gets
    0). Any other loss is called once per image slice of ``logits`` (and of
    ``clean_logits``). Either way from the given logits: no forward here.

    Args:
        loss_fn: an attack loss (see :mod:`robustseg.attacks.losses`).
        logits: ``[B, C, H, W]``.
        labels: ``[B, H, W]`` labels (or the target mask when targeted).
        **loss_args: ``step``, ``steps``, ``ignore_index``, ``targeted`` and the rest of
            :func:`loss_arguments`.

    Returns:
        ``[B]`` values, differentiable where ``logits`` is.
    """
    if declares(loss_fn, "reduction"):
        per_pixel = loss_fn(logits, labels, reduction="none", **loss_args)
        counts = (labels != loss_args["ignore_index"]).sum(dim=(1, 2)).clamp_(min=1)
        return per_pixel.flatten(1).sum(dim=1) / counts
    clean = loss_args.pop("clean_logits", None)
    values = []
    for i in range(logits.shape[0]):
        extra = {} if clean is None else {"clean_logits": clean[i : i + 1]}
        values.append(loss_fn(logits[i : i + 1], labels[i : i + 1], **loss_args, **extra))
    return torch.stack(values).flatten()


def per_image_loss_gradient(
    forward: Forward,
    loss_fn: Callable[..., torch.Tensor],
    x: torch.Tensor,
    labels: torch.Tensor,
    *,
    backward: bool = True,
    **loss_args: Any,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """Per-image losses at ``x``, their gradient and the logits: one forward, one backward.

    The gradient is that of the sum of the per-image losses (:func:`per_image_loss`), so
    each image's gradient is its own loss's, whatever its batch-mates; taken with respect
    to ``x`` only, as in :func:`loss_gradient`.

    Args:
        forward: ``forward(x) -> logits``.
        loss_fn: an attack loss.
        x: the point to evaluate at.
        labels: ``[B, H, W]`` labels (or the target mask when targeted).
        backward: ``False`` to skip the backward (the gradient is then ``None``).
        **loss_args: as for :func:`per_image_loss`.

    Returns:
        ``(values [B] detached, gradient like x or None, logits detached)``.
    """
    with torch.enable_grad() if backward else torch.no_grad():
        x.requires_grad_(backward)
        logits = forward(x)
        values = per_image_loss(loss_fn, logits, labels, **loss_args)
        grad = torch.autograd.grad(values.sum(), x)[0] if backward else None
    x.requires_grad_(False)
    return values.detach(), grad, logits.detach()


def direction_(grad: torch.Tensor, norm: str) -> torch.Tensor:
    """``grad`` turned, in place, into the steepest-ascent direction of unit step.

    L-inf: its sign; L2: ``grad / ||grad||_2`` per image (a zero gradient stays zero).
    """
    if norm == "linf":
        return grad.sign_()
    batch = grad.shape[0]
    grad_norms = grad.view(batch, -1).norm(p=2, dim=1) + L2_DIVISION_EPS
    return grad.div_(grad_norms.view(batch, 1, 1, 1))


def per_image_score(
    logits: torch.Tensor, labels: torch.Tensor, *, ignore_index: int, targeted: bool
) -> torch.Tensor:
    """How well an attack did on each image, for keeping the best of several restarts.

    Args:
        logits: the model's logits on the adversarial images ``[B, C, H, W]``.
        labels: ``[B, H, W]`` labels (or the target mask when ``targeted``).
        ignore_index: the label value that does not count.
        targeted: score pixels predicted as their target instead of misclassified ones.

    Returns:
        ``[B]`` floats: the fraction of valid pixels misclassified (untargeted) or
        predicted as their target (targeted).
    """
    pred = predicted_labels(logits)
    valid = labels != ignore_index
    hit = (pred == labels) if targeted else (pred != labels)
    count = valid.sum(dim=(1, 2)).clamp_(min=1)
    return (hit & valid).sum(dim=(1, 2)).float() / count
