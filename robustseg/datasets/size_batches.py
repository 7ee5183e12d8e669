"""Batches of images of one size, for datasets of mixed sizes at their native size.

Images of different sizes cannot be stacked into one batch. :class:`SizeBatchSampler`
groups the dataset's indices by image size (from :func:`image_sizes`) and batches each
group: exact (no padding, no resizing), deterministic given the seed, every item exactly
once (unless ``drop_last`` drops a group's incomplete batch). The loaders of
:mod:`robustseg.engine` use it by themselves when a dataset's sizes differ.

Example:
    >>> sampler = SizeBatchSampler([(4, 4), (4, 6), (4, 4), (4, 6), (4, 4)], batch_size=2)
    >>> list(sampler)      # in dataset order: consecutive items of one size
    [[0], [1], [2], [3], [4]]
    >>> list(SizeBatchSampler([(4, 4), (4, 6), (4, 4), (4, 6), (4, 4)], 2, in_order=False))
    [[0, 2], [1, 3], [4]]
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
from torch.utils.data import Sampler, Subset

from robustseg.errors import ConfigError
from robustseg.seeding import derive_seed
from robustseg.validation import check_bool, check_int, check_positive_int

__all__ = ["SizeBatchSampler", "image_sizes"]

logger = logging.getLogger(__name__)

Size = tuple[int, int]

_BATCH_STREAM = 0x512E
_WARNED: set[str] = set()


def image_sizes(dataset: Any) -> list[Size] | None:
    """The ``(H, W)`` of every item of ``dataset`` without loading the items, if known.

    Asks the dataset's ``item_sizes()`` (every robustseg dataset has one) and sees through
    ``torch.utils.data.Subset`` and the loaders' index wrapper (a ``dataset`` attribute).

    Args:
        dataset: any map-style dataset.

    Returns:
        One size per item, or ``None`` when the dataset cannot tell.
    """
    if isinstance(dataset, Subset):
        inner = image_sizes(dataset.dataset)
        return None if inner is None else [inner[i] for i in dataset.indices]
    sizes = getattr(dataset, "item_sizes", None)
    if callable(sizes):
        found = sizes()
        return None if found is None else [(int(h), int(w)) for h, w in found]
    inner_dataset = getattr(dataset, "dataset", None)
    return None if inner_dataset is None else image_sizes(inner_dataset)


class SizeBatchSampler(Sampler[list[int]]):
    """Batches of dataset indices whose images all have one size.

    - ``shuffle=False, in_order=True`` (evaluation): the batches are runs of consecutive
      items of one size, at most ``batch_size`` long, so the batches in turn give the items
      in dataset order (interleaved sizes give short batches).
    - ``shuffle=False, in_order=False``: each size's items in index order, cut into
      batches; the batches ordered by their first index (fewer, fuller batches; a caller
      that keeps results per item puts them back in order by index).
    - ``shuffle=True`` (training): each size's items in a seeded random order, cut into
      batches, the batches of all sizes in a seeded random order; a new order per
      :meth:`set_epoch`.

    Args:
        sizes: the ``(H, W)`` of each item (:func:`image_sizes`).
        batch_size: items per batch, >= 1.
        shuffle: random order (training).
        drop_last: drop each size's incomplete last batch (as a DataLoader drops its
            last); a size with fewer than ``batch_size`` items then gives no batch at all
            (logged as a warning; an error when no size fills a batch).
        seed: the seed of the random order.
        in_order: without shuffle, keep dataset order (see above).

    Raises:
        ConfigError: invalid arguments, or ``drop_last`` with no size filling a batch.
    """

    def __init__(
        self,
        sizes: Sequence[Size],
        batch_size: int,
        *,
        shuffle: bool = False,
        drop_last: bool = False,
        seed: int = 0,
        in_order: bool = True,
    ) -> None:
        self.sizes = [(int(h), int(w)) for h, w in sizes]
        self.batch_size = check_positive_int(batch_size, "batch_size")
        self.shuffle = check_bool("shuffle", shuffle)
        self.drop_last = check_bool("drop_last", drop_last)
        self.seed = check_int("seed", seed)
        self.in_order = check_bool("in_order", in_order)
        self.epoch = 0
        self.groups: dict[Size, list[int]] = {}
        for index, size in enumerate(self.sizes):
            self.groups.setdefault(size, []).append(index)
        if self.drop_last:
            self._check_full_batches()

    def _check_full_batches(self) -> None:
        """Warn about the sizes ``drop_last`` leaves out; refuse when it leaves out all."""
        size = self.batch_size
        small = [f"{h}x{w} ({len(g)})" for (h, w), g in self.groups.items() if len(g) < size]
        if len(small) == len(self.groups):
            raise ConfigError(
                f"Expected at least one image size with a full batch of {size} images, but "
                f"the {len(self.sizes)} images have {len(small)} sizes of fewer (drop_last)",
                hint="resize the images (image_size=...) or lower the batch size",
            )
        warning = (
            f"images of sizes {', '.join(small)} are fewer than a batch of {size} and are "
            f"dropped (drop_last); resize them or lower the batch size"
        )
        if small and warning not in _WARNED:  # once, not every epoch's loader again
            _WARNED.add(warning)
            logger.warning(warning)

    def set_epoch(self, epoch: int) -> None:
        """Use the random order of training epoch ``epoch``."""
        self.epoch = check_int("epoch", epoch, minimum=0)

    def _cut(self, indices: list[int]) -> list[list[int]]:
        batches = [
            indices[i : i + self.batch_size] for i in range(0, len(indices), self.batch_size)
        ]
        if self.drop_last and batches and len(batches[-1]) < self.batch_size:
            batches.pop()
        return batches

    def _runs(self) -> list[list[int]]:
        batches: list[list[int]] = []
        for index, size in enumerate(self.sizes):
            last = batches[-1] if batches else None
            if last is not None and self.sizes[last[0]] == size and len(last) < self.batch_size:
                last.append(index)
            else:
                batches.append([index])
        if self.drop_last:
            batches = [b for b in batches if len(b) == self.batch_size]
        return batches

    def batches(self) -> list[list[int]]:
        """This epoch's batches, in the order they are yielded."""
        if not self.shuffle:
            if self.in_order:
                return self._runs()
            grouped = [b for group in self.groups.values() for b in self._cut(group)]
            return sorted(grouped, key=lambda batch: batch[0])
        rng = np.random.default_rng(derive_seed(self.seed, _BATCH_STREAM, self.epoch))
        batches = []
        for group in self.groups.values():
            order = rng.permutation(len(group))
            batches += self._cut([group[i] for i in order])
        return [batches[i] for i in rng.permutation(len(batches))]

    def __iter__(self) -> Iterator[list[int]]:
        return iter(self.batches())

    def __len__(self) -> int:
        return len(self.batches())
