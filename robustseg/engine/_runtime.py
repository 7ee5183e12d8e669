"""Seeding, autocast and the DataLoader plumbing shared by train and evaluate.

The device choice is :func:`robustseg.engine.distributed.resolve_device` (it depends on the
process's rank), re-exported here for the modules that import it from this one.
"""

from __future__ import annotations

import contextlib
import random
from collections.abc import Iterable
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from robustseg.engine.distributed import resolve_device

__all__ = [
    "IndexedDataset",
    "autocast",
    "make_loader",
    "resolve_device",
    "seed_everything",
    "worker_init_fn",
]


def seed_everything(seed: int) -> None:
    """Seed python's ``random``, numpy's global RNG and torch (CPU and every CUDA device)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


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
) -> DataLoader[Any]:
    """A DataLoader over :class:`IndexedDataset` with a seeded generator and workers.

    With ``batch_sampler`` (the batches of dataset indices to load, e.g. one rank's shard),
    ``batch_size``, ``shuffle`` and ``drop_last`` are not used.
    """
    generator = torch.Generator()
    generator.manual_seed(seed)
    common: dict[str, Any] = {
        "num_workers": num_workers,
        "pin_memory": pin_memory,
        "generator": generator,
        "worker_init_fn": worker_init_fn if num_workers > 0 else None,
        "persistent_workers": False,
    }
    if batch_sampler is not None:
        return DataLoader(IndexedDataset(dataset), batch_sampler=batch_sampler, **common)
    return DataLoader(
        IndexedDataset(dataset),
        batch_size=batch_size,
        shuffle=shuffle,
        drop_last=drop_last,
        **common,
    )


def autocast(device: torch.device, enabled: bool) -> contextlib.AbstractContextManager[Any]:
    """Mixed precision for ``device`` (float16 on CUDA, bfloat16 elsewhere) or a no-op."""
    if not enabled:
        return contextlib.nullcontext()
    dtype = torch.float16 if device.type == "cuda" else torch.bfloat16
    return torch.autocast(device_type=device.type, dtype=dtype)
