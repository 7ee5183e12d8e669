"""Micro-batches that fit a memory budget, and the out-of-memory fallback.

:class:`MicroBatcher` runs a batch as consecutive micro-batches (slices of it, in order).
With a budget (``max_memory``, bytes) it sizes them from the cost of one image:

- on CUDA the first image of the first batch runs alone (it is part of the evaluation, not
  extra work) and the peak of ``torch.cuda.max_memory_allocated`` above what was allocated
  before it is its cost;
- on other devices a probe estimates it: one forward pass of one image with autograd on,
  counting the bytes of every tensor autograd saves for the backward pass (weights aside)
  plus the logits, times two (the backward pass's gradients are about as large again).
  That is the memory an attack's gradient step needs; a clean pass needs less. The
  evaluation keeps the estimate per model, so it is probed once, not once per evaluation.

The cost is kept per pixel, so batches of other image sizes (``--image-size native``) get
micro-batches of their own size: ``budget / (cost per pixel * pixels per image)`` images,
at least one. Without a budget a batch runs whole.

Whatever the sizes, ``torch.OutOfMemoryError`` halves the micro-batch and retries it (the
smaller size is kept for the batches after it), so an image never fails for memory where a
smaller batch would pass; only a single image that does not fit raises.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from robustseg.errors import ConfigError

__all__ = ["MicroBatcher", "estimate_bytes", "parse_memory"]

_UNITS = {
    "": 1,
    "b": 1,
    "k": 2**10,
    "kib": 2**10,
    "kb": 10**3,
    "m": 2**20,
    "mib": 2**20,
    "mb": 10**6,
    "g": 2**30,
    "gib": 2**30,
    "gb": 10**9,
    "t": 2**40,
    "tib": 2**40,
    "tb": 10**12,
}
_SIZE = re.compile(r"^\s*([0-9]+(?:\.[0-9]*)?)\s*([a-zA-Z]*)\s*$")


def parse_memory(value: Any, name: str = "max_memory") -> int | None:
    """A memory size in bytes: an int, or text like ``"4GiB"``, ``"500MiB"``, ``"2GB"``.

    Binary units (``KiB``, ``MiB``, ``GiB``, ``TiB`` and the bare ``K``, ``M``, ``G``,
    ``T``) are powers of 1024, decimal ones (``KB``, ``MB``, ``GB``, ``TB``) of 1000; a number
    without a unit is bytes. Case does not matter.

    Args:
        value: the size, or ``None`` (no budget).
        name: the argument's name, for the error.

    Returns:
        The size in bytes, or ``None``.

    Raises:
        ConfigError: not a positive size.
    """
    if value is None:
        return None
    if isinstance(value, int) and not isinstance(value, bool):
        if value > 0:
            return value
    elif isinstance(value, str) and (match := _SIZE.match(value)):
        unit = _UNITS.get(match.group(2).lower())
        if unit is not None and float(match.group(1)) > 0:
            return max(1, int(float(match.group(1)) * unit))
    raise ConfigError(
        f"Expected argument `{name}` to be a positive memory size like '4GiB' or '500MiB' "
        f"(or a number of bytes), but got {value!r}",
        hint="units: KiB/MiB/GiB/TiB (powers of 1024), KB/MB/GB/TB (powers of 1000)",
    )


def estimate_bytes(model: nn.Module, images: torch.Tensor) -> int:
    """Estimate the memory a gradient step of ``model`` on ``images`` needs (see the module).

    Args:
        model: the model (its parameters' gradients are not touched).
        images: the images to probe with, usually one.

    Returns:
        Twice the bytes of the tensors autograd saves plus the logits, in bytes.
    """
    storages: dict[int, int] = {}
    held = {t.untyped_storage().data_ptr() for t in (*model.parameters(), *model.buffers())}

    def pack(tensor: torch.Tensor) -> torch.Tensor:
        storage = tensor.untyped_storage()
        if storage.data_ptr() not in held:  # weights are allocated already
            storages[storage.data_ptr()] = storage.nbytes()
        return tensor

    probe = images.detach().clone().requires_grad_(True)
    with torch.enable_grad(), torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        logits = model(probe)
    total = sum(storages.values()) + logits.numel() * logits.element_size()
    return 2 * int(total)


class MicroBatcher:
    """Runs batches as micro-batches under a memory budget, halving them on out-of-memory.

    Args:
        max_memory: the budget in bytes for the memory torch allocates on the device during a
            micro-batch (what is allocated already, model and batch, included), or ``None``.
        device: where the batches run.
        estimate: ``estimate(start, stop)`` -> the bytes images ``start:stop`` of the current
            batch need; used off CUDA (see the module docs).
    """

    def __init__(
        self,
        max_memory: int | None,
        device: torch.device,
        estimate: Callable[[int, int], int] | None = None,
    ) -> None:
        self.max_memory = max_memory
        self.device = device
        self.estimate = estimate
        self.bytes_per_pixel: float | None = None
        self.max_pixels = math.inf  # the OOM fallback's cap: images * pixels per micro-batch
        self.sizes: list[int] = []  # every micro-batch run, for tests and benchmarks

    def _budget_images(self, pixels: int) -> float:
        if self.max_memory is None or self.bytes_per_pixel is None:
            return math.inf
        free = self.max_memory - self._allocated()
        return max(1.0, free // (self.bytes_per_pixel * pixels))

    def _allocated(self) -> int:
        if self.device.type == "cuda":
            return int(torch.cuda.memory_allocated(self.device))
        return 0

    def size(self, count: int, pixels: int) -> int:
        """Images per micro-batch for ``count`` images of ``pixels`` pixels each."""
        cap = math.inf if math.isinf(self.max_pixels) else max(1.0, self.max_pixels // pixels)
        return int(min(count, cap, self._budget_images(pixels)))

    def _measure(self, step: Callable[[int, int], None], start: int, pixels: int) -> int:
        """Set the per-pixel cost from image ``start``; returns how many images ran (0, 1)."""
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            before = torch.cuda.memory_allocated(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self._step(step, start, start + 1)
            peak = torch.cuda.max_memory_allocated(self.device) - before
            self.bytes_per_pixel = max(1.0, peak / pixels)
            return 1
        used = self.estimate(start, start + 1) if self.estimate is not None else 0
        self.bytes_per_pixel = max(1.0, used / pixels)
        return 0

    def _step(self, step: Callable[[int, int], None], start: int, stop: int) -> None:
        step(start, stop)
        self.sizes.append(stop - start)

    def run(self, count: int, pixels: int, step: Callable[[int, int], None]) -> None:
        """Run ``step(start, stop)`` over images ``0:count`` of a batch, in order.

        ``step`` must either finish a slice or leave no trace of it (it is retried in halves
        on ``torch.OutOfMemoryError``).

        Args:
            count: images in the batch.
            pixels: pixels per image (``H * W``).
            step: processes one slice of the batch.

        Raises:
            torch.OutOfMemoryError: a single image does not fit.
        """
        start = 0
        if self.max_memory is not None and self.bytes_per_pixel is None:
            start = self._measure(step, 0, pixels)
        while start < count:
            size = self.size(count - start, pixels)
            try:
                self._step(step, start, start + size)
            except torch.OutOfMemoryError:
                if size == 1:
                    raise
                self.max_pixels = (size // 2) * pixels
            else:
                start += size
                continue
            if self.device.type == "cuda":  # after the except: the failed slice is freed
                torch.cuda.empty_cache()
