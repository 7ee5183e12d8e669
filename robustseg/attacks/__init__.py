"""Adversarial attacks in pixel space [0, 1]; registry ``ATTACKS``.

Built-in entries: ``fgsm``, ``pgd``, ``bim``, ``segpgd``, ``cospgd``, ``apgd``, ``sea``,
the gradient-free ``random-search``, the fitted attacks ``universal`` (one perturbation
for all images) and ``patch`` (a universal floor patch under EOT; kornia), which learn on
training images with ``fit`` before they are applied, the torchattacks adapter's
``ta:<ClassName>`` (for
example ``ta:PGD``) and the adv-lib adapter's minimal-norm ``advlib:<attack>`` (for
example ``advlib:alma_prox``); torchattacks and adv-lib are imported only when such an
entry is created. Every attack is an :class:`Attack`, created by name with
``ATTACKS.create`` or from a spec with the data's arguments by :func:`create_attack`; what
the bench reads about an attack (its threat family, iterations, strength rank ...) is
declared on its class and read by :mod:`robustseg.attacks.traits`::

    >>> import torch
    >>> from robustseg import ATTACKS
    >>> attack = ATTACKS.create("pgd", eps=0.01, steps=3)
    >>> attack.name, attack.norm
    ('pgd', 'linf')

Losses are a registry of their own, :data:`~robustseg.attacks.losses.LOSSES`
(``ce``, ``segpgd``, ``cospgd``, ``masked-ce``, ``balanced-masked-ce``, ``js``); targeted
goals are in :mod:`robustseg.attacks.targets`.
The building blocks of attack and defense plugins are public and stable: the step loop
(:mod:`robustseg.attacks.steps`), the input checks (:mod:`robustseg.attacks.checks`),
the random source (:mod:`robustseg.seeding`) and the argument checks
(:mod:`robustseg.validation`).
"""

from robustseg.attacks import advlib_adapter as _advlib_adapter  # noqa: F401  (registers advlib:*)
from robustseg.attacks import patch as _patch  # noqa: F401  (registers patch)
from robustseg.attacks.apgd import APGD
from robustseg.attacks.base import Attack
from robustseg.attacks.bim import BIM
from robustseg.attacks.cospgd import CosPGD
from robustseg.attacks.creation import create_attack
from robustseg.attacks.fgsm import FGSM
from robustseg.attacks.fitted import FittedAttack
from robustseg.attacks.fitted_files import load_fitted
from robustseg.attacks.losses import LOSSES
from robustseg.attacks.pgd import PGD
from robustseg.attacks.random_search import RandomSearch
from robustseg.attacks.sea import SEA, dataset_level_worst, per_image_worst
from robustseg.attacks.segpgd import SegPGD
from robustseg.attacks.targets import TARGET_GOALS, make_target
from robustseg.attacks.torchattacks_adapter import SUPPORTED, UNSUPPORTED, TorchAttack
from robustseg.attacks.universal import Universal

__all__ = [
    "APGD",
    "BIM",
    "FGSM",
    "LOSSES",
    "PGD",
    "SEA",
    "SUPPORTED",
    "TARGET_GOALS",
    "UNSUPPORTED",
    "Attack",
    "CosPGD",
    "FittedAttack",
    "RandomSearch",
    "SegPGD",
    "TorchAttack",
    "Universal",
    "create_attack",
    "dataset_level_worst",
    "load_fitted",
    "make_target",
    "per_image_worst",
]
