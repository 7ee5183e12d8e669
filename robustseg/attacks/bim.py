"""The basic iterative method (Kurakin et al. 2017): ``bim``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

from robustseg.attacks.pgd import PGD, default_alpha
from robustseg.registry import ATTACKS

__all__ = ["BIM"]

#: Kurakin et al. take ``steps = 1.25 * eps / alpha``, hence ``alpha = 1.25 * eps / steps``.
BIM_ALPHA_FACTOR = 1.25


@ATTACKS.register("bim", description="BIM (Kurakin et al. 2017): iterative FGSM, no random start.")
class BIM(PGD):
    """The basic iterative method (Kurakin, Goodfellow & Bengio, "Adversarial Examples in
    the Physical World", ICLR workshop 2017), also called I-FGSM.

    Norm: L-inf (L2 allowed). PGD from the clean image (no random start, so ``seed``
    has no effect): ``steps`` sign-gradient steps of size ``alpha`` clipped to the eps
    ball and to [0, 1].

    Defaults: ``eps = 0.01`` (pixel space), ``steps = 10``,
    ``alpha = 1.25 * eps / steps`` (Kurakin et al.'s ``steps = 1.25 eps / alpha``),
    ``loss = "ce"``.

    Arguments: those of :class:`~robustseg.attacks.pgd.PGD` except ``random_start`` and
    ``restarts``, which BIM fixes to ``False`` and 1.
    """

    name = "bim"
    strength_rank = 1
    fixed_parameters: ClassVar[Mapping[str, Any]] = {"random_start": False, "restarts": 1}

    def _default_alpha(self) -> float:
        return default_alpha(self.eps, self.steps, BIM_ALPHA_FACTOR)
