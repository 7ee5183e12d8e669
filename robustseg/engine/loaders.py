"""The batches train and evaluate run: DataLoaders, and each rank's share of the batches.

Shards: evaluation splits the *batches* a single process would run (contiguous runs of
whole batches per rank, :func:`shard_batches`), so every rank computes exactly the batches
one process would have computed, bit for bit, and the gathered per-image results equal the
single-process ones. Training uses :class:`ShardedBatchSampler`: the global batches of a
single process (same seeded order), each rank taking its contiguous slice of every batch.

:func:`make_loader` batches a dataset whose images differ in size (``image_size="native"``
on a folder of mixed sizes) by size, with
:class:`~robustseg.datasets.size_batches.SizeBatchSampler`; :func:`collate` refuses a
batch of mixed sizes with a message naming the items, where the stacking error would not.
"""

from __future__ import annotations

import random
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler, default_collate

from robustseg.datasets.size_batches import SizeBatchSampler, image_sizes
from robustseg.errors import ConfigError, DataError

__all__ = [
    "IndexedDataset",
    "ShardedBatchSampler",
    "check_global_batch",
    "collate",
    "count_batches",
    "eval_shard",
    "make_loader",
    "shard_batches",
    "worker_init_fn",
]


def worker_init_fn(worker_id: int) -> None:
    """Seed python and numpy in a DataLoader worker from the seed torch gave it."""
    seed = torch.initial_seed() % 2**32
    random.seed(seed)
    np.random.seed(seed)


class IndexedDataset(Dataset[tuple[torch.Tensor, torch.Tensor, int]]):
    """Yields ``(image, mask, index)`` so the loop knows each item's dataset index."""

    def __init__(self, dataset: Dataset[Any]) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor, int]:
        image, mask = self.dataset[index]
        return image, mask, index


def collate(batch: list[tuple[torch.Tensor, torch.Tensor, int]]) -> Any:
    """Stack ``(image, mask, index)`` items into batch tensors, as the default collate does.

    Raises:
        DataError: the images differ in size, naming two of the items and their sizes.
    """
    first = tuple(batch[0][0].shape[-2:]) if batch else ()
    for image, _, index in batch[1:]:
        size = tuple(image.shape[-2:])
        if size != first:
            shown = "x".join(map(str, first)), "x".join(map(str, size))
            raise DataError(
                f"Expected the images of one batch to have one size, but dataset item "
                f"{batch[0][2]} is {shown[0]} and item {index} is {shown[1]}",
                hint="give an image_size to resize them; a dataset whose item_sizes() "
                "reports each size is batched by size",
            )
    return default_collate(batch)


def make_loader(
    dataset: Dataset[Any],
    *,
    batch_size: int,
    shuffle: bool,
    seed: int,
    num_workers: int,
    drop_last: bool,
    pin_memory: bool,
    batch_sampler: Iterable[list[int]] | None = None,
    in_order: bool = True,
) -> DataLoader[Any]:
    """A DataLoader over :class:`IndexedDataset` with a seeded generator and workers.

    With ``batch_sampler`` (the batches of dataset indices to load, e.g. one rank's shard),
    ``batch_size``, ``shuffle`` and ``drop_last`` are not used. Without one, a dataset whose
    :func:`~robustseg.datasets.size_batches.image_sizes` differ is batched by size
    (:class:`~robustseg.datasets.size_batches.SizeBatchSampler` with ``batch_size``,
    ``shuffle``, ``drop_last``, ``seed`` and ``in_order``: unshuffled batches then give the
    items in dataset order).
    """
    generator = torch.Generator()
    generator.manual_seed(seed)
    common: dict[str, Any] = {
        "num_workers": num_workers,
        "pin_memory": pin_memory,
        "generator": generator,
        "worker_init_fn": worker_init_fn if num_workers > 0 else None,
        "persistent_workers": False,
        "collate_fn": collate,
    }
    if batch_sampler is None:
        sizes = image_sizes(dataset)
        if sizes is not None and len(set(sizes)) > 1:
            batch_sampler = SizeBatchSampler(
                sizes,
                batch_size,
                shuffle=shuffle,
                drop_last=drop_last,
                seed=seed,
                in_order=in_order,
            )
    if batch_sampler is not None:
        return DataLoader(IndexedDataset(dataset), batch_sampler=batch_sampler, **common)
    return DataLoader(
        IndexedDataset(dataset),
        batch_size=batch_size,
        shuffle=shuffle,
        drop_last=drop_last,
        **common,
    )


def count_batches(
    dataset: Dataset[Any], *, batch_size: int, shuffle: bool, drop_last: bool, in_order: bool = True
) -> int:
    """How many batches :func:`make_loader` yields for ``dataset`` (without a batch sampler).

    ``len(dataset) // batch_size`` (or its ceiling without ``drop_last``) for images of one
    size; the batches of :class:`~robustseg.datasets.size_batches.SizeBatchSampler` when
    the sizes differ (e.g. for a training schedule's number of steps).

    Args:
        dataset: the dataset.
        batch_size: items per batch.
        shuffle: as given to :func:`make_loader` (training).
        drop_last: as given to :func:`make_loader`.
        in_order: as given to :func:`make_loader` (unshuffled batches only).

    Returns:
        The number of batches of one epoch.
    """
    sizes = image_sizes(dataset)
    if sizes is not None and len(set(sizes)) > 1:
        sampler = SizeBatchSampler(
            sizes, batch_size, shuffle=shuffle, drop_last=drop_last, in_order=in_order
        )
        return len(sampler)
    length = len(dataset)  # type: ignore[arg-type]
    return length // batch_size if drop_last else -(-length // batch_size)


def eval_shard(dataset: Dataset[Any], batch_size: int, *, rank: int, world: int) -> list[list[int]]:
    """The evaluation batches of ``rank`` out of ``world``, for images of any sizes.

    Images of one size: :func:`shard_batches`. Mixed sizes:
    the unshuffled batches of :func:`make_loader` (runs of one size, in dataset order) cut
    into ``world`` contiguous parts whose numbers of batches differ by at most one, so the
    ranks' batches in rank order are still in dataset order.

    Args:
        dataset: the evaluated dataset (its ``item_sizes()`` decide the batches).
        batch_size: the most images of one batch.
        rank: the rank whose part is returned, in ``[0, world)``.
        world: how many ranks share the evaluation.

    Returns:
        The dataset indices of each of the rank's batches; no batch for a rank beyond
        the number of batches.
    """
    length = len(dataset)  # type: ignore[arg-type]
    sizes = image_sizes(dataset)
    if sizes is None or len(set(sizes)) < 2:
        return shard_batches(length, batch_size, rank=rank, world=world)
    batches = SizeBatchSampler(sizes, batch_size).batches()
    return batches[rank * len(batches) // world : (rank + 1) * len(batches) // world]


def shard_batches(n: int, batch_size: int, *, rank: int, world: int) -> list[list[int]]:
    """The evaluation batches of one rank: a contiguous run of a single process's batches.

    One process would run ``[0, b), [b, 2b), ...`` (the last batch possibly short); the
    batches are split into ``world`` contiguous runs whose lengths differ by at most one,
    so concatenating the ranks' results in rank order gives dataset order.

    Args:
        n: number of items.
        batch_size: items per batch.
        rank: this rank.
        world: number of ranks.

    Returns:
        The batches (lists of dataset indices) of ``rank``; empty when there are fewer
        batches than ranks.
    """
    batches = [list(range(s, min(s + batch_size, n))) for s in range(0, n, batch_size)]
    per, extra = divmod(len(batches), world)
    start = rank * per + min(rank, extra)
    return batches[start : start + per + (1 if rank < extra else 0)]


def check_global_batch(batch_size: int, world: int) -> None:
    """Refuse a global batch that does not split evenly over the ``world`` processes.

    Raises:
        ConfigError: ``batch_size`` is not a multiple of ``world``, naming both.
    """
    if batch_size % world:
        raise ConfigError(
            f"Expected the batch size ({batch_size}) to be a multiple of the number of "
            f"processes ({world}) for distributed training",
            hint="the batch size is global: each process gets batch_size / WORLD_SIZE",
        )


class ShardedBatchSampler(Sampler[list[int]]):
    """This rank's part of the batches a single process would train on.

    The global batches are those of a single process's shuffled DataLoader with a generator
    seeded ``seed`` (same permutation, same dropped ragged batch); rank ``r`` takes items
    ``[r * b / world, (r + 1) * b / world)`` of every global batch of size ``b``, so the
    union of the ranks' batches of step ``k`` is exactly the single-process batch ``k``.

    Args:
        n: number of items.
        batch_size: the global batch size (a multiple of ``world``).
        seed: the seed of the single-process loader's generator.
        rank: this rank.
        world: number of ranks.

    Raises:
        ConfigError: ``batch_size`` is not a multiple of ``world``.
    """

    def __init__(self, n: int, batch_size: int, *, seed: int, rank: int, world: int) -> None:
        check_global_batch(batch_size, world)
        self.n = n
        self.batch_size = batch_size
        self.seed = seed
        self.rank = rank
        self.world = world

    def global_batches(self) -> list[list[int]]:
        """The single-process batches (same draws from the same seeded generator)."""
        generator = torch.Generator()
        generator.manual_seed(self.seed)
        loader: DataLoader[Any] = DataLoader(
            range(self.n),  # type: ignore[arg-type]
            batch_size=self.batch_size,
            shuffle=True,
            drop_last=True,
            generator=generator,
        )
        return [batch.tolist() for batch in loader]

    def __iter__(self) -> Iterator[list[int]]:
        local = self.batch_size // self.world
        for batch in self.global_batches():
            yield batch[self.rank * local : (self.rank + 1) * local]

    def __len__(self) -> int:
        return self.n // self.batch_size
