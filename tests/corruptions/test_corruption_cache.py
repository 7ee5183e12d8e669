"""Corrupted batches kept across models (robustseg.corruptions.cache)."""

from __future__ import annotations

from typing import Any

import pytest
import torch

from robustseg import DATASETS
from robustseg.corruptions import CORRUPTIONS, evaluate_corruptions
from robustseg.corruptions.cache import CorruptionCache
from robustseg.corruptions.evaluate import CorruptedImages
from robustseg.engine import build_model
from robustseg.errors import ConfigError


@pytest.fixture(scope="module")
def data() -> Any:
    return DATASETS.create("synthetic-indoor", split="test", image_size=32, num_items=4, seed=1)


class CountingCorruption:
    """A plugin-style corruption that counts its calls (gaussian noise underneath)."""

    name = "counting"
    family = "other"

    def __init__(self) -> None:
        self.inner = CORRUPTIONS.create("gaussian_noise")
        self.calls = 0

    def __call__(self, images: Any, severity: int, *, seed: int = 0, sample_ids: Any = None) -> Any:
        self.calls += 1
        return self.inner(images, severity, seed=seed, sample_ids=sample_ids)


def test_two_models_share_the_corrupted_batches_and_score_the_same(data: Any) -> None:
    names, severities = ["gaussian_noise", "robot:rain"], [1, 4]
    models = [
        build_model("segformer", variant="tiny", num_classes=2, seed=s).eval() for s in (0, 1)
    ]
    cache = CorruptionCache()
    kept = [
        evaluate_corruptions(m, data, names, severities, batch_size=3, device="cpu", cache=cache)
        for m in models
    ]
    plain = [
        evaluate_corruptions(m, data, names, severities, batch_size=3, device="cpu") for m in models
    ]
    cells = len(names) * len(severities) * 2  # two batches (3 + 1 images) per cell
    assert (cache.misses, cache.hits, len(cache)) == (cells, cells, cells)
    for cached, fresh in zip(kept, plain, strict=True):
        assert cached.to_dict() == fresh.to_dict()  # the same numbers, bit for bit
    assert kept[0].miou("gaussian_noise", 4) != kept[1].miou("gaussian_noise", 4)


def test_a_hit_returns_the_corruption_of_those_images_only(data: Any) -> None:
    images = torch.stack([data[i][0] for i in range(len(data))])
    corruption = CountingCorruption()
    cache = CorruptionCache()
    corrupt = CorruptedImages(corruption, 3, seed=0, cache=cache)  # type: ignore[arg-type]
    first = corrupt(None, images, None, sample_ids=[0, 1, 2, 3])  # type: ignore[arg-type]
    again = corrupt(None, images.clone(), None, sample_ids=[0, 1, 2, 3])  # type: ignore[arg-type]
    assert corruption.calls == 1 and torch.equal(first, again)
    again.zero_()  # the caller owns what it gets: the kept batch is untouched
    assert torch.equal(corrupt(None, images, None, sample_ids=[0, 1, 2, 3]), first)  # type: ignore[arg-type]
    changed = images.clone()
    changed[0, 0, 0, 0] = 1.0 - changed[0, 0, 0, 0]  # one value of one image
    corrupt(None, changed, None, sample_ids=[0, 1, 2, 3])  # type: ignore[arg-type]
    corrupt(None, images, None, sample_ids=[4, 5, 6, 7])  # type: ignore[arg-type]
    CorruptedImages(corruption, 3, seed=1, cache=cache)(None, images, None, sample_ids=[0, 1, 2, 3])  # type: ignore[arg-type]
    CorruptedImages(corruption, 2, seed=0, cache=cache)(None, images, None, sample_ids=[0, 1, 2, 3])  # type: ignore[arg-type]
    assert corruption.calls == 5 and cache.misses == 5 and cache.hits == 2


def test_the_size_bound_drops_the_least_recently_used(data: Any) -> None:
    images = torch.stack([data[i][0] for i in range(2)])
    size = images.numel() * images.element_size()
    corruption = CountingCorruption()
    cache = CorruptionCache(max_bytes=2 * size)
    by_seed = {s: CorruptedImages(corruption, 1, seed=s, cache=cache) for s in range(3)}  # type: ignore[arg-type]
    for seed in (0, 1, 0, 2):  # 0 used again, so 1 is the least recently used when 2 comes
        by_seed[seed](None, images, None)  # type: ignore[arg-type]
    assert len(cache) == 2 and cache.nbytes == 2 * size
    calls = corruption.calls
    by_seed[0](None, images, None)  # type: ignore[arg-type]
    assert corruption.calls == calls
    by_seed[1](None, images, None)  # type: ignore[arg-type]
    assert corruption.calls == calls + 1
    nothing_kept = CorruptionCache(max_bytes=size - 1)
    CorruptedImages(corruption, 1, cache=nothing_kept)(None, images, None)  # type: ignore[arg-type]
    assert len(nothing_kept) == 0 and nothing_kept.nbytes == 0


def test_bad_cache_arguments() -> None:
    with pytest.raises(ConfigError, match="`max_bytes`"):
        CorruptionCache(max_bytes=-1)
    with pytest.raises(ConfigError, match=r"`cache`.*CorruptionCache"):
        CorruptedImages(CORRUPTIONS.create("fog"), 1, cache={})  # type: ignore[arg-type]
