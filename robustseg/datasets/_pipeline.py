"""Private base of the built-in datasets: numpy loading, then the resize/augment pipeline."""

from __future__ import annotations

import operator
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from robustseg.datasets.base import IGNORE_INDEX, SegDataset
from robustseg.datasets.transforms import SegTransform, build_transform, item_rng, parse_size
from robustseg.errors import ConfigError
from robustseg.validation import parse_bool

__all__ = ["FREE_SPACE", "PipelineDataset"]

#: The classes of the binary free-space datasets: ``class_names`` and ``free_class``.
FREE_SPACE: dict[str, Any] = {"class_names": ("obstacle", "free"), "free_class": 1}


class PipelineDataset(SegDataset):
    """A :class:`SegDataset` whose subclasses implement ``_load(index)`` returning numpy arrays.

    ``__getitem__`` converts ``_load``'s ``(image float32 [H, W, 3] in [0, 1], mask int64
    [H, W])`` to tensors and applies :func:`~robustseg.datasets.transforms.build_transform`
    with a generator from ``(seed, epoch, index)``.

    Args:
        split: the split's name.
        class_names: one name per class.
        image_size: output size (int or ``(H, W)``), ``None`` or ``"native"`` for the native
            size.
        augment: train-time augmentation (``True``, ``False`` or a ``SegTransform``); the
            strings true/false, yes/no, on/off, 1/0 are accepted, anything else is an error.
        seed: the augmentation seed.
        ignore_index: the unlabeled mask value.
        free_class: the class index of free space, if any.

    Raises:
        ConfigError: invalid arguments.
    """

    def __init__(
        self,
        split: str,
        class_names: Sequence[str],
        *,
        image_size: int | Sequence[int] | str | None,
        augment: bool | SegTransform,
        seed: int,
        ignore_index: int = IGNORE_INDEX,
        free_class: int | None = None,
    ) -> None:
        super().__init__(split, class_names, ignore_index=ignore_index, free_class=free_class)
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
            raise ConfigError(f"Expected argument `seed` to be an int, but got {seed!r}")
        self.seed = int(seed)
        self.image_size = parse_size(image_size)
        if not isinstance(augment, SegTransform):  # "no" from a config or the CLI is False
            augment = parse_bool("augment", augment)
        self.augment = augment
        self.transform = build_transform(self.image_size, augment)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Tell the dataset the training epoch, so random augmentation differs per epoch.

        Raises:
            ConfigError: ``epoch`` is not an int >= 0.
        """
        if isinstance(epoch, bool) or not isinstance(epoch, int | np.integer) or epoch < 0:
            raise ConfigError(f"Expected argument `epoch` to be an int >= 0, but got {epoch!r}")
        self.epoch = int(epoch)

    def _load(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _native_sizes(self) -> list[tuple[int, int]] | None:
        """Each item's size before the pipeline (``None``: unknown without loading)."""
        return None

    def item_sizes(self) -> list[tuple[int, int]] | None:
        """The output size of every item: ``image_size`` when given, else the native sizes.

        The default augmentation keeps the size it is given; a custom ``SegTransform``
        without ``image_size`` may change it, so then the sizes are unknown (``None``).
        """
        if self.image_size is not None:
            return [self.image_size] * len(self)
        if isinstance(self.augment, SegTransform):
            return None
        return self._native_sizes()

    def _index(self, index: int) -> int:
        try:
            i = operator.index(index)
        except TypeError:
            raise TypeError(
                f"{type(self).__name__} indices must be integers, not {type(index).__name__}"
            ) from None
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(
                f"Index {index} is out of range for {type(self).__name__} of {n} items"
            )
        return i

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Item ``index``: ``(image [3, H, W] float32 in [0, 1], mask [H, W] int64)``.

        Raises:
            IndexError: out of range.
            DataError: the item's files are corrupt or inconsistent.
        """
        i = self._index(index)
        image_np, mask_np = self._load(i)
        # Channels first in numpy (much cheaper than torch's permute().contiguous() here);
        # always copies, so callers may modify items in place without touching any cache.
        chw = np.array(np.transpose(image_np, (2, 0, 1)), dtype=np.float32, order="C")
        image = torch.from_numpy(chw)
        mask = torch.from_numpy(np.array(mask_np, dtype=np.int64, order="C"))
        if len(self.transform):
            image, mask = self.transform(image, mask, item_rng(self.seed, self.epoch, i))
            image, mask = image.contiguous(), mask.contiguous()
        return image, mask

    def describe(self) -> dict[str, Any]:
        """The base description plus image size, augmentation and seed."""
        augment: Any = self.augment
        if isinstance(augment, SegTransform):
            augment = augment.describe()
        return {
            **super().describe(),
            "image_size": list(self.image_size) if self.image_size else None,
            "augment": augment,
            "transform": self.transform.describe(),
            "seed": self.seed,
        }
