"""CosPGD (Agnihotri & Keuper 2024): ``cospgd``, PGD with the CosPGD loss."""

from __future__ import annotations

from robustseg.attacks.pgd import PresetLossPGD
from robustseg.registry import ATTACKS

__all__ = ["CosPGD"]


@ATTACKS.register(
    "cospgd", description="CosPGD (Agnihotri & Keuper 2024): PGD, CE weighted by cosine, L-inf/L2."
)
class CosPGD(PresetLossPGD):
    """CosPGD (Agnihotri, Jung & Keuper, "CosPGD: an efficient white-box adversarial
    attack for pixel-wise prediction tasks", ICML 2024).

    Norm: L-inf (default) or L2. :class:`~robustseg.attacks.pgd.PGD` with the
    :func:`~robustseg.attacks.losses.cospgd_loss`: the per-pixel CE is weighted by the
    detached cosine similarity of ``softmax(logits)`` and ``onehot(label)``, so pixels
    that are still confidently correct weigh most (targeted: ``1 - cos`` to the target).
    ``ATTACKS.create("pgd", loss="cospgd")`` is the same attack.

    Defaults: ``eps = 0.01`` (pixel space), ``steps = 10``, ``alpha = 2.5 * eps / steps``,
    random start on, 1 restart.

    Args:
        eps: radius of the ball in pixel space.
        norm: ``"linf"`` or ``"l2"``.
        steps: number of iterations ``T`` (>= 1).
        alpha: step size (> 0); ``None`` for ``2.5 * eps / steps``.
        random_start: start from a random point of the ball.
        restarts: random restarts (>= 1), keeping the per-image worst case.
        ignore_index: label value of unlabelled pixels.
        seed: seed of the random starts.
        targeted: attack towards a target; implied by ``target``.
        target: a target mask or a named goal (``"obstacle-to-free"``, ...).
        free_class: free-space class index for the named goals.

    Raises:
        ConfigError: an invalid argument, naming it.
    """

    name = "cospgd"
    preset_loss = "cospgd"
