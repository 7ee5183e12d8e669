"""CosPGD (Agnihotri & Keuper 2024): ``cospgd``, PGD with the CosPGD loss."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

from robustseg.attacks.pgd import PGD
from robustseg.registry import ATTACKS

__all__ = ["CosPGD"]


@ATTACKS.register(
    "cospgd", description="CosPGD (Agnihotri & Keuper 2024): PGD, CE weighted by cosine, L-inf/L2."
)
class CosPGD(PGD):
    """CosPGD (Agnihotri, Jung & Keuper, "CosPGD: an efficient white-box adversarial
    attack for pixel-wise prediction tasks", ICML 2024).

    Norm: L-inf (default) or L2. :class:`~robustseg.attacks.pgd.PGD` with the
    :func:`~robustseg.attacks.losses.cospgd_loss`: the per-pixel CE is weighted by the
    detached cosine similarity of ``softmax(logits)`` and ``onehot(label)``, so pixels
    that are still confidently correct weigh most (targeted: ``1 - cos`` to the target).
    ``ATTACKS.create("pgd", loss="cospgd")`` is the same attack, with PGD's defaults and
    arguments (``loss`` is fixed).
    """

    name = "cospgd"
    strength_rank = 2
    fixed_parameters: ClassVar[Mapping[str, Any]] = {"loss": "cospgd"}
