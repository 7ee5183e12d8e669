"""Segmentation datasets honouring the :class:`SegDataset` contract; registry ``DATASETS``.

Built-ins: ``synthetic-indoor`` (:class:`SyntheticIndoor`, procedurally rendered by the
ray caster in :mod:`robustseg.datasets.synthetic`, no download), ``freespace-folder``
(:class:`FreeSpaceFolder`, the paper's layout), ``folder`` (:class:`FolderDataset`, any
image/mask directories) and ``camvid`` (:class:`CamVid`).
Every dataset takes ``split``, ``image_size`` (``"native"`` keeps each image's size),
``augment`` and ``seed``; the transforms live in :mod:`robustseg.datasets.transforms`.
:func:`carve_validation` holds a validation split out of a training split (by scene), and
:class:`SizeBatchSampler` batches images of mixed sizes by size.
"""

from robustseg.datasets.base import IGNORE_INDEX, SegDataset
from robustseg.datasets.camvid import CAMVID_CLASSES, CamVid
from robustseg.datasets.folder import FolderDataset
from robustseg.datasets.freespace_folder import FreeSpaceFolder
from robustseg.datasets.size_batches import SizeBatchSampler, image_sizes
from robustseg.datasets.synthetic import SceneInfo, SyntheticIndoor
from robustseg.datasets.transforms import (
    NATIVE,
    ColorJitter,
    Compose,
    RandomHorizontalFlip,
    RandomScaledCrop,
    Resize,
    SegTransform,
    build_transform,
    default_augmentation,
    item_rng,
    resize_image,
    resize_mask,
)
from robustseg.datasets.val_split import CarvedSplit, carve_validation, holdout_indices

__all__ = [
    "CAMVID_CLASSES",
    "IGNORE_INDEX",
    "NATIVE",
    "CamVid",
    "CarvedSplit",
    "ColorJitter",
    "Compose",
    "FolderDataset",
    "FreeSpaceFolder",
    "RandomHorizontalFlip",
    "RandomScaledCrop",
    "Resize",
    "SceneInfo",
    "SegDataset",
    "SegTransform",
    "SizeBatchSampler",
    "SyntheticIndoor",
    "build_transform",
    "carve_validation",
    "default_augmentation",
    "holdout_indices",
    "image_sizes",
    "item_rng",
    "resize_image",
    "resize_mask",
]
