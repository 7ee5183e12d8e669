"""SegPGD (Gu et al. 2022): ``segpgd``, PGD with the SegPGD loss."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

from robustseg.attacks.pgd import PGD
from robustseg.registry import ATTACKS

__all__ = ["SegPGD"]


@ATTACKS.register(
    "segpgd", description="SegPGD (Gu et al. 2022): PGD re-weighting fooled pixels, L-inf/L2."
)
class SegPGD(PGD):
    """SegPGD (Gu, Zhao, Tresp & Torr, "SegPGD: An Effective and Efficient Adversarial
    Attack for Evaluating and Boosting Segmentation Robustness", ECCV 2022).

    Norm: L-inf (default) or L2. :class:`~robustseg.attacks.pgd.PGD` with the
    :func:`~robustseg.attacks.losses.segpgd_loss`: at step ``t`` of ``T`` the per-pixel CE
    of correctly classified pixels weighs ``1 - lam`` and of misclassified ones ``lam``,
    ``lam = (t - 1) / (2 T)``. ``ATTACKS.create("pgd", loss="segpgd")`` is the same attack,
    with PGD's defaults and arguments (``loss`` is fixed).
    """

    name = "segpgd"
    strength_rank = 3
    fixed_parameters: ClassVar[Mapping[str, Any]] = {"loss": "segpgd"}
