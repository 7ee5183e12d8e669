"""Adversarial attacks in pixel space [0, 1]; registry ``ATTACKS``.

Built-in entries: ``fgsm``, ``pgd``, ``bim``, ``segpgd``, ``cospgd`` and the torchattacks
adapter's ``ta:<ClassName>`` (for example ``ta:PGD``; torchattacks is imported only when
such an entry is created). Every attack is an :class:`Attack`::

    >>> import torch
    >>> from robustseg import ATTACKS
    >>> attack = ATTACKS.create("pgd", eps=0.01, steps=3)
    >>> attack.name, attack.norm
    ('pgd', 'linf')

Losses are a registry of their own, :data:`~robustseg.attacks.losses.LOSSES`
(``ce``, ``segpgd``, ``cospgd``); targeted goals are in :mod:`robustseg.attacks.targets`.
The building blocks of attack and defense plugins are public and stable: the step loop
(:mod:`robustseg.attacks.steps`), the input checks (:mod:`robustseg.attacks.checks`),
the random source (:mod:`robustseg.seeding`) and the argument checks
(:mod:`robustseg.validation`).
"""

from robustseg.attacks.base import Attack
from robustseg.attacks.bim import BIM
from robustseg.attacks.cospgd import CosPGD
from robustseg.attacks.fgsm import FGSM
from robustseg.attacks.losses import LOSSES
from robustseg.attacks.pgd import PGD
from robustseg.attacks.segpgd import SegPGD
from robustseg.attacks.targets import TARGET_GOALS, make_target
from robustseg.attacks.torchattacks_adapter import SUPPORTED, UNSUPPORTED, TorchAttack

__all__ = [
    "BIM",
    "FGSM",
    "LOSSES",
    "PGD",
    "SUPPORTED",
    "TARGET_GOALS",
    "UNSUPPORTED",
    "Attack",
    "CosPGD",
    "SegPGD",
    "TorchAttack",
    "make_target",
]
