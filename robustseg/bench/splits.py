"""The bench's dataset splits: each split built from the config, its first N items, and the
in-memory copy of the test split that every cell shares."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from robustseg.bench.config import DEFAULT_VAL_SPLIT
from robustseg.datasets.base import SegDataset
from robustseg.datasets.val_split import carve_validation
from robustseg.errors import ConfigError
from robustseg.registry import DATASETS

if TYPE_CHECKING:
    from robustseg.bench.config import BenchConfig

__all__ = ["InMemoryDataset", "SubsetDataset", "build_split", "build_train_val"]


class SubsetDataset(SegDataset):
    """The first ``length`` items of a dataset, keeping its classes and metadata."""

    def __init__(self, base: SegDataset, length: int) -> None:
        self.splits = (base.split,)
        super().__init__(
            base.split, base.class_names, ignore_index=base.ignore_index, free_class=base.free_class
        )
        self.base = base
        self.length = min(length, len(base))

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        if not 0 <= index < self.length:
            raise IndexError(index)
        return self.base[index]

    def set_epoch(self, epoch: int) -> None:
        """Forward the epoch to the underlying dataset (its augmentation)."""
        super().set_epoch(epoch)
        self.base.set_epoch(epoch)

    def item_sizes(self) -> list[tuple[int, int]] | None:
        """The base's image sizes of the first ``length`` items (``None``: unknown)."""
        sizes = self.base.item_sizes()
        return None if sizes is None else sizes[: self.length]

    def item_scenes(self) -> list[str | None] | None:
        """The base's scenes of the first ``length`` items (``None``: no scenes)."""
        scenes = self.base.item_scenes()
        return None if scenes is None else scenes[: self.length]

    def describe(self) -> dict[str, Any]:
        """The base dataset's description with the subset length."""
        return {**self.base.describe(), "subset": self.length}


class InMemoryDataset(SegDataset):
    """A dataset loaded once into memory, so that every bench cell shares the loading.

    Args:
        images: ``[N, 3, H, W]`` float tensor.
        masks: ``[N, H, W]`` int64 tensor.
        like: the dataset it was loaded from (classes, ignore index, description).
    """

    def __init__(
        self,
        images: torch.Tensor | list[torch.Tensor],
        masks: torch.Tensor | list[torch.Tensor],
        like: SegDataset,
    ) -> None:
        self.splits = (like.split,)
        super().__init__(
            like.split, like.class_names, ignore_index=like.ignore_index, free_class=like.free_class
        )
        self.images = images
        self.masks = masks
        self._description = like.describe()

    @classmethod
    def from_dataset(cls, dataset: SegDataset) -> InMemoryDataset:
        """Load every item of ``dataset``: stacked, or a list when the sizes differ."""
        items = [dataset[i] for i in range(len(dataset))]
        if len({tuple(image.shape) for image, _ in items}) > 1:
            return cls([image for image, _ in items], [mask for _, mask in items], dataset)
        images = torch.stack([image for image, _ in items])
        masks = torch.stack([mask for _, mask in items])
        return cls(images, masks, dataset)

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.images[index], self.masks[index]

    def item_sizes(self) -> list[tuple[int, int]]:
        """The ``(H, W)`` of every image (the loaders batch mixed sizes by size)."""
        return [(int(image.shape[-2]), int(image.shape[-1])) for image in self.images]

    def describe(self) -> dict[str, Any]:
        """The description of the dataset it was loaded from."""
        return self._description


def _create(config: BenchConfig, split: str, *, train: bool) -> SegDataset:
    """One split of the configured dataset, whole (resized; augmented if a training split)."""
    kwargs: dict[str, Any] = {
        "split": split,
        "image_size": config.image_size,
        "seed": config.seed,
        **dict(config.dataset_args),
    }
    if config.data_root is not None:
        kwargs["root"] = config.data_root
    if not train and "augment" in kwargs:
        kwargs["augment"] = False  # augmentation (if asked for) is for training only
    return DATASETS.create(config.dataset, **kwargs)


def _first(dataset: SegDataset, limit: int) -> SegDataset:
    return SubsetDataset(dataset, limit) if limit and limit < len(dataset) else dataset


def build_split(config: BenchConfig, split: str, *, train: bool) -> SegDataset:
    """Create one split of the configured dataset (resized; augmented if a training split)."""
    limit = config.max_train_items if train else config.max_test_items
    return _first(_create(config, split, train=train), limit)


def build_train_val(config: BenchConfig) -> tuple[SegDataset, SegDataset | None]:
    """The training split and the validation split: the dataset's own ``val_split``, else
    ``val_fraction`` of the training split held out (by scene), else none.

    Only the default ``val_split`` (``"val"``) falls back to a held-out part when the dataset
    has no such split; another name is the dataset's split or an error (a typo must not
    quietly train on a carved validation set). The validation part is carved from the whole
    training split (before ``max_train_items``) and read without augmentation.

    Raises:
        ConfigError: a ``val_split`` other than the default that the dataset does not have.
    """
    splits = getattr(DATASETS.get(config.dataset), "splits", ())
    chosen = config.val_split and config.val_split != DEFAULT_VAL_SPLIT
    if chosen or config.val_split in splits:
        train_set = build_split(config, config.train_split, train=True)
        try:
            return train_set, build_split(config, config.val_split, train=False)
        except ConfigError as error:
            raise ConfigError(f"`val_split`: {error}", hint=error.hint) from error
    if not config.val_split or not config.val_fraction:
        return build_split(config, config.train_split, train=True), None
    train_part, val_part = carve_validation(
        _create(config, config.train_split, train=True),
        fraction=config.val_fraction,
        seed=config.seed,
        val_source=_create(config, config.train_split, train=False),
    )
    return _first(train_part, config.max_train_items), val_part
