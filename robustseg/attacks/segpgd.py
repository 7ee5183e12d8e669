"""SegPGD (Gu et al. 2022): ``segpgd``, PGD with the SegPGD loss."""

from __future__ import annotations

from robustseg.attacks.pgd import PresetLossPGD
from robustseg.registry import ATTACKS

__all__ = ["SegPGD"]


@ATTACKS.register(
    "segpgd", description="SegPGD (Gu et al. 2022): PGD re-weighting fooled pixels, L-inf/L2."
)
class SegPGD(PresetLossPGD):
    """SegPGD (Gu, Zhao, Tresp & Torr, "SegPGD: An Effective and Efficient Adversarial
    Attack for Evaluating and Boosting Segmentation Robustness", ECCV 2022).

    Norm: L-inf (default) or L2. :class:`~robustseg.attacks.pgd.PGD` with the
    :func:`~robustseg.attacks.losses.segpgd_loss`: at step ``t`` of ``T`` the per-pixel CE
    of correctly classified pixels weighs ``1 - lam`` and of misclassified ones ``lam``,
    ``lam = (t - 1) / (2 T)``. ``ATTACKS.create("pgd", loss="segpgd")`` is the same attack.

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

    name = "segpgd"
    preset_loss = "segpgd"
