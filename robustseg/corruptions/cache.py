"""Corrupted batches kept for reuse: :class:`CorruptionCache`.

A corruption's output depends on the images, the corruption and its arguments, the severity,
the seed and the sample ids, never on the model. Evaluating several models on the same test
split under the same corruptions (every defense of a benchmark) therefore corrupts the same
batches again for each model; the common corruptions run on the CPU one image at a time and
cost far more than a small model's forward pass. A cache shared by those evaluations
corrupts each batch once::

    cache = CorruptionCache()
    for model in models:
        evaluate_corruptions(model, test, names, cache=cache)

An entry is found by the corruption (its type and ``describe()``: a plugin corruption with
arguments describes them), the severity, the seed, the sample ids and the batch's content (a
digest of its bytes, shape, dtype and device), so a changed image, another seed or other
sample ids miss and are corrupted anew. The least recently used entries are dropped beyond
``max_bytes``.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor

from robustseg.attacks.checks import check_sample_ids
from robustseg.validation import check_int

__all__ = ["CorruptionCache"]

#: Default size bound of a cache: 1 GiB of corrupted images.
DEFAULT_MAX_BYTES = 1 << 30


def _digest(images: Tensor) -> str:
    """A digest of the batch's values, shape, dtype and device."""
    data = images.detach().to("cpu").contiguous()
    h = hashlib.blake2b(digest_size=16)
    h.update(repr((tuple(data.shape), str(data.dtype), str(images.device))).encode())
    h.update(data.view(torch.uint8).numpy().tobytes() if data.numel() else b"")
    return h.hexdigest()


class CorruptionCache:
    """Corrupted batches by (corruption, severity, seed, sample ids, batch content).

    Args:
        max_bytes: the most bytes of corrupted images kept; the least recently used entries
            go first. An entry larger than this is not kept.

    Attributes:
        hits: lookups answered from the cache.
        misses: lookups that corrupted the batch.
    """

    def __init__(self, max_bytes: int = DEFAULT_MAX_BYTES) -> None:
        self.max_bytes = check_int("max_bytes", max_bytes, minimum=0)
        self.hits = 0
        self.misses = 0
        self._entries: OrderedDict[tuple[Any, ...], Tensor] = OrderedDict()
        self._bytes = 0

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def nbytes(self) -> int:
        """Bytes of corrupted images held now."""
        return self._bytes

    def get_or_corrupt(
        self,
        corruption: dict[str, Any],
        severity: int,
        seed: int,
        images: Tensor,
        sample_ids: Sequence[int] | Tensor | None,
        corrupt: Callable[[], Tensor],
    ) -> Tensor:
        """The corrupted ``images``: a copy of the kept result, or ``corrupt()``'s, kept.

        Args:
            corruption: the corruption's identity (type, name and arguments), part of the key.
            severity: its severity.
            seed: its seed.
            images: the batch it corrupts.
            sample_ids: the batch's sample ids (or ``None``).
            corrupt: computes the corrupted batch on a miss.
        """
        ids = check_sample_ids(sample_ids, images.shape[0])
        key = (
            json.dumps(corruption, sort_keys=True, default=str),
            severity,
            seed,
            None if ids is None else tuple(ids),
            _digest(images),
        )
        kept = self._entries.get(key)
        if kept is not None:
            self.hits += 1
            self._entries.move_to_end(key)
            return kept.clone()
        self.misses += 1
        out = corrupt()
        size = out.numel() * out.element_size()
        if size <= self.max_bytes:
            self._entries[key] = out.detach().clone()
            self._bytes += size
            while self._bytes > self.max_bytes:
                _, dropped = self._entries.popitem(last=False)
                self._bytes -= dropped.numel() * dropped.element_size()
        return out
