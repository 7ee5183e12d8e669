"""The dataset contract: :class:`SegDataset`."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch.utils.data import Dataset

from robustseg.errors import ConfigError

__all__ = ["IGNORE_INDEX", "SegDataset"]

IGNORE_INDEX = 255


class SegDataset(Dataset[tuple[torch.Tensor, torch.Tensor]]):
    """Base class of robustseg's datasets: one split of image/mask pairs.

    Items are ``(image, mask)``: ``image`` a float tensor ``[3, H, W]`` in [0, 1], ``mask``
    an int64 tensor ``[H, W]`` with values in ``0 .. num_classes - 1`` or ``ignore_index``.

    Attributes:
        split: the split's name (``train``, ``val``, ``test``, ...).
        class_names: one name per class; ``num_classes`` is its length.
        ignore_index: the mask value of unlabeled pixels (255).
        free_class: for free-space datasets, the class index of free space (the safety rates
            count obstacle pixels predicted as this class); ``None`` otherwise.
    """

    splits: tuple[str, ...] = ("train", "test")

    def __init__(
        self,
        split: str,
        class_names: Sequence[str],
        *,
        ignore_index: int = IGNORE_INDEX,
        free_class: int | None = None,
    ) -> None:
        if split not in self.splits:
            raise ConfigError(
                f"Unknown split '{split}' for dataset {type(self).__name__}",
                hint=f"available splits: {', '.join(self.splits)}",
            )
        if free_class is not None and not 0 <= free_class < len(class_names):
            raise ConfigError(f"Expected `free_class` in [0, {len(class_names)}), got {free_class}")
        self.split = split
        self.class_names = tuple(class_names)
        self.ignore_index = ignore_index
        self.free_class = free_class

    @property
    def num_classes(self) -> int:
        """Number of classes (``len(class_names)``)."""
        return len(self.class_names)

    def __len__(self) -> int:
        raise NotImplementedError

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def set_epoch(self, epoch: int) -> None:
        """Tell the dataset the training epoch, so random augmentation differs per epoch."""
        self.epoch = epoch

    def item_sizes(self) -> list[tuple[int, int]] | None:
        """The ``(H, W)`` of every item's image, in index order, or ``None`` when unknown.

        The loaders batch items of one size together when the sizes differ (images of
        mixed sizes at their native size); a dataset that cannot tell without loading every
        item returns ``None`` (the default).
        """
        return None

    def item_scenes(self) -> list[str | None] | None:
        """The scene of every item, in index order, or ``None`` when items have no scenes.

        Items of one scene (frames of one sequence, images of one room) are near-duplicates:
        :func:`~robustseg.datasets.val_split.carve_validation` keeps them on one side of a
        split. ``None`` entries are items of their own; the default is ``None``.
        """
        return None

    def describe(self) -> dict[str, object]:
        """A JSON-serialisable description (used in config hashes and reports)."""
        return {
            "class": type(self).__name__,
            "split": self.split,
            "num_items": len(self),
            "class_names": list(self.class_names),
            "ignore_index": self.ignore_index,
            "free_class": self.free_class,
        }
