"""Defenses (training objectives); registry ``DEFENSES``. Feature distances: ``DISTANCES``.

Built-in defenses: ``none``, ``at`` (Madry et al. 2018), ``mixed-at`` (Goodfellow et al.
2015 / Kannan et al. 2018), ``hidden-at`` (An et al. 2024), ``patch-at`` (universal
adversarial training against a floor patch, Shafahi et al. 2020), ``gaussian`` (Gaussian
data augmentation for randomized smoothing, Cohen et al. 2019) and ``as-is`` (no training:
the given model as it is). Built-in distances for ``hidden-at``: ``mse``, ``l1``,
``cosine``, ``kl``, ``infonce``.

Example:
    >>> from robustseg import DEFENSES
    >>> DEFENSES.list()[:5]
    ['as-is', 'at', 'gaussian', 'hidden-at', 'mixed-at']
"""

from robustseg.defenses import distances
from robustseg.defenses.as_is import AsIs
from robustseg.defenses.at import AdversarialTraining
from robustseg.defenses.base import (
    DEFAULT_TRAINING_ATTACK,
    Defense,
    SampleIds,
    check_batch,
    segmentation_ce,
)
from robustseg.defenses.distances import Distance
from robustseg.defenses.gaussian import GaussianAugmentation
from robustseg.defenses.hidden_at import HiddenAdversarialTraining
from robustseg.defenses.mixed_at import MixedAdversarialTraining
from robustseg.defenses.none import NoDefense
from robustseg.defenses.patch_at import PatchAdversarialTraining

__all__ = [
    "DEFAULT_TRAINING_ATTACK",
    "AdversarialTraining",
    "AsIs",
    "Defense",
    "Distance",
    "GaussianAugmentation",
    "HiddenAdversarialTraining",
    "MixedAdversarialTraining",
    "NoDefense",
    "PatchAdversarialTraining",
    "SampleIds",
    "check_batch",
    "distances",
    "segmentation_ce",
]
