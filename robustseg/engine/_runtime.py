"""Devices, seeding, autocast and the DataLoader plumbing shared by train and evaluate."""

from __future__ import annotations

import contextlib
import random
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from robustseg.errors import ConfigError

_SEED_MOD = 2**63 - 1


def resolve_device(device: str | torch.device) -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; other strings are checked.

    Raises:
        ConfigError: an unknown device string, or CUDA asked for but not available.
    """
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError):
        raise ConfigError(
            "Expected argument `device` to be 'auto', 'cpu', 'cuda' or 'cuda:N', "
            f"but got {device!r}"
        ) from None
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"Device '{device}' was asked for, but CUDA is not available")
    return resolved


def derive_seed(seed: int, *parts: int) -> int:
    """A seed for a sub-stream (epoch, worker, ...) of ``seed``, deterministic."""
    value = seed
    for part in parts:
        value = (value * 1_000_003 + part + 1) % _SEED_MOD
    return value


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


@contextlib.contextmanager
def eval_mode(model: torch.nn.Module) -> Iterator[None]:
    """``model`` in eval mode for the block; every submodule's mode restored after."""
    saved = [(m, m.training) for m in model.modules()]
    model.eval()
    try:
        yield
    finally:
        for module, mode in saved:
            module.training = mode
