"""Segmentation datasets honouring the :class:`SegDataset` contract; registry ``DATASETS``.

Built-ins: ``synthetic-indoor`` (:class:`SyntheticIndoor`, procedurally rendered by the
ray caster in :mod:`robustseg.datasets.synthetic`, no download), ``freespace-folder``
(:class:`FreeSpaceFolder`, the paper's layout), ``folder`` (:class:`FolderDataset`, any
image/mask directories) and ``camvid`` (:class:`CamVid`).
Every dataset takes ``split``, ``image_size``, ``augment`` and ``seed``; the transforms live
in :mod:`robustseg.datasets.transforms`.
"""

from robustseg.datasets.base import IGNORE_INDEX, SegDataset
from robustseg.datasets.camvid import CAMVID_CLASSES, CamVid
from robustseg.datasets.folder import FolderDataset
from robustseg.datasets.freespace_folder import FreeSpaceFolder
from robustseg.datasets.synthetic import SceneInfo, SyntheticIndoor
from robustseg.datasets.transforms import (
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

__all__ = [
    "CAMVID_CLASSES",
    "IGNORE_INDEX",
    "CamVid",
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
    "SyntheticIndoor",
    "build_transform",
    "default_augmentation",
    "item_rng",
    "resize_image",
    "resize_mask",
]
