"""Reproducible randomness: seeds derived from a seed, and per-image random sources.

Public and stable for plugins: an attack that draws its random start from
:class:`RandomSource` is reproducible from its seed and independent of batch-mates, like
the built-ins. The engine derives epoch and worker seeds with the same :func:`derive_seed`.
"""

from __future__ import annotations

import hashlib
import operator
from collections.abc import Sequence

import torch

from robustseg.errors import ConfigError

__all__ = ["RandomSource", "derive_seed"]

_MASK64 = (1 << 64) - 1


def _splitmix64(value: int) -> int:
    value = (value + 0x9E3779B97F4A7C15) & _MASK64
    value = ((value ^ (value >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    value = ((value ^ (value >> 27)) * 0x94D049BB133111EB) & _MASK64
    return value ^ (value >> 31)


def _as_int(what: str, value: object) -> int:
    """``value`` as an integer: an integer as it is (numpy's and 0-d tensors' too), a string
    hashed stably (BLAKE2b)."""
    if isinstance(value, str):
        digest = hashlib.blake2b(value.encode("utf-8"), digest_size=8).digest()
        return int.from_bytes(digest, "little")
    try:
        if isinstance(value, bool):
            raise TypeError
        return operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise ConfigError(
            f"Expected {what} of derive_seed to be an int or a str, but got "
            f"{type(value).__name__} {value!r}",
            hint="derive_seed(seed, epoch, 'stream-name', sample_id)",
        ) from None


def derive_seed(seed: int | str, *parts: int | str) -> int:
    """A 64-bit seed for the sub-stream ``parts`` (sample id, epoch, a name...) of ``seed``.

    A hash (splitmix64) folded over the seed and every part, so nearby seeds and parts
    give unrelated streams. A string (a stream's name, an image's file name) stands for
    the 64-bit integer of its BLAKE2b digest, the same on every machine and run.

    Args:
        seed: the seed, an int or a str.
        *parts: the sub-stream, ints or strs.

    Returns:
        A seed in ``0 .. 2**64 - 1``.

    Raises:
        ConfigError: a seed or part that is neither an int nor a str (a float, None, a
            bool, a tensor), naming it.

    Example:
        >>> derive_seed(0, 1) == derive_seed(0, 1) != derive_seed(1, 0)
        True
        >>> derive_seed(0, "noise") == derive_seed(0, "noise") != derive_seed(0, "start")
        True
    """
    value = _splitmix64(_as_int("`seed`", seed) & _MASK64)
    for index, part in enumerate(parts):
        value = _splitmix64(value ^ (_as_int(f"part {index + 1}", part) & _MASK64))
    return value


class RandomSource:
    """Fills tensors with random numbers, reproducibly from a seed.

    Without ``sample_ids`` one generator seeded with ``seed`` fills the whole batch (so a
    draw equals ``torch.manual_seed(seed)`` followed by the same draw on the global
    generator, which is how the torchattacks reference checks inject the same start).
    With ``sample_ids`` image ``i`` is filled from its own generator seeded with
    ``derive_seed(seed, sample_ids[i])``, so an image's draws do not depend on its
    batch-mates or on the batch order.

    Args:
        seed: the attack's seed.
        sample_ids: one id per image, or ``None``.
        device: where the tensors to fill live (generators are created there).

    Example:
        >>> import torch
        >>> pair = RandomSource(3, [7, 8], "cpu").normal_(torch.empty(2, 4))
        >>> alone = RandomSource(3, [8], "cpu").normal_(torch.empty(1, 4))
        >>> torch.equal(pair[1:], alone)
        True
    """

    def __init__(
        self, seed: int, sample_ids: Sequence[int] | None, device: torch.device | str
    ) -> None:
        self.seed = seed
        self.sample_ids = None if sample_ids is None else list(sample_ids)
        device = torch.device(device)
        if self.sample_ids is None:
            self._generators = [torch.Generator(device=device).manual_seed(seed)]
        else:
            self._generators = [
                torch.Generator(device=device).manual_seed(derive_seed(seed, sid))
                for sid in self.sample_ids
            ]

    def uniform_(self, tensor: torch.Tensor, low: float, high: float) -> torch.Tensor:
        """Fill ``tensor`` (batch first) with U(low, high) in place and return it."""
        if self.sample_ids is None:
            return tensor.uniform_(low, high, generator=self._generators[0])
        for row, generator in zip(tensor, self._generators, strict=True):
            row.uniform_(low, high, generator=generator)
        return tensor

    def normal_(self, tensor: torch.Tensor) -> torch.Tensor:
        """Fill ``tensor`` (batch first) with N(0, 1) in place and return it."""
        if self.sample_ids is None:
            return tensor.normal_(generator=self._generators[0])
        for row, generator in zip(tensor, self._generators, strict=True):
            row.normal_(generator=generator)
        return tensor
