"""Micro-batching under a memory budget and the out-of-memory fallback of evaluate."""

from __future__ import annotations

from typing import Any

import pytest
import torch
from batch_rounding import assert_confusions_match, assert_predictions_match

from robustseg import ATTACKS, DATASETS
from robustseg.engine import build_model, evaluate
from robustseg.engine.microbatch import MicroBatcher, estimate_bytes, parse_memory
from robustseg.errors import ConfigError
from robustseg.models import SegModel


class Limited(SegModel):
    """A real tiny model that records each forward's batch size and, like a GPU that is too
    small, raises a real ``torch.OutOfMemoryError`` for batches of more than ``limit``."""

    def __init__(self, inner: SegModel, limit: int | None = None) -> None:
        super().__init__(
            inner.num_classes, mean=inner.mean.flatten().tolist(), std=inner.std.flatten().tolist()
        )
        self.inner, self.limit = inner, limit
        self.seen: list[int] = []

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        if self.limit is not None and x_normalized.shape[0] > self.limit:
            raise torch.OutOfMemoryError(
                f"CUDA out of memory: a batch of {x_normalized.shape[0]} does not fit"
            )
        self.seen.append(int(x_normalized.shape[0]))
        return self.inner.predict(x_normalized)


@pytest.fixture(scope="module")
def data() -> Any:
    return DATASETS.create("synthetic-indoor", split="test", image_size=32, num_items=6, seed=3)


@pytest.fixture(scope="module")
def inner() -> SegModel:
    return build_model("segformer", variant="tiny", num_classes=2, seed=0).eval()


def _pgd() -> Any:
    return ATTACKS.create("pgd", eps=0.05, steps=2, seed=1)


def test_parse_memory_units_and_errors() -> None:
    assert parse_memory(None) is None
    assert parse_memory(1234) == 1234
    assert parse_memory("4GiB") == 4 * 2**30
    assert parse_memory("500MiB") == 500 * 2**20
    assert parse_memory("2gb") == 2 * 10**9
    assert parse_memory("1.5K") == 1536
    assert parse_memory(" 77 ") == 77
    for bad in ("4 lots", "0MiB", "-1GiB", "", 0, -5, True, 1.5, "GiB"):
        with pytest.raises(ConfigError, match="`max_memory`"):
            parse_memory(bad)


@pytest.mark.parametrize("attacked", [False, True], ids=["clean", "pgd"])
def test_budget_splits_batches_and_keeps_every_score(
    data: Any, inner: SegModel, attacked: bool
) -> None:
    whole_model, split_model = Limited(inner), Limited(inner)
    settings: dict[str, Any] = {"batch_size": 6, "device": "cpu", "keep_predictions": True}
    whole = evaluate(whole_model, data, attack=_pgd() if attacked else None, **settings)
    one_image = estimate_bytes(inner, data[0][0][None])
    # A budget of two images' estimated cost: micro-batches of 2, each attacked with its own
    # sample ids; per-image matrices, predictions and the attack equal the unsplit run's.
    split = evaluate(
        split_model,
        data,
        attack=_pgd() if attacked else None,
        max_memory=2 * one_image + one_image // 2,
        **settings,
    )
    assert set(whole_model.seen) == {6}
    assert split_model.seen[0] == 1 and set(split_model.seen[1:]) == {2}  # the probe, then 2s
    assert_confusions_match(split.per_image_confusion, whole.per_image_confusion)
    assert split.predictions is not None and whole.predictions is not None
    assert_predictions_match(split.predictions, whole.predictions)
    assert split.attack == whole.attack


@pytest.mark.parametrize("attacked", [False, True], ids=["clean", "pgd"])
def test_out_of_memory_halves_the_micro_batch(data: Any, inner: SegModel, attacked: bool) -> None:
    reference = evaluate(
        inner, data, attack=_pgd() if attacked else None, batch_size=6, device="cpu"
    )
    small = Limited(inner, limit=2)  # a batch of 6 fails, so does 3; 1 works (6 -> 3 -> 1)
    result = evaluate(small, data, attack=_pgd() if attacked else None, batch_size=6, device="cpu")
    assert set(small.seen) == {1}
    assert_confusions_match(result.per_image_confusion, reference.per_image_confusion)


def test_a_single_image_that_does_not_fit_raises(data: Any, inner: SegModel) -> None:
    with pytest.raises(torch.OutOfMemoryError, match="batch of 1"):
        evaluate(Limited(inner, limit=0), data, batch_size=4, device="cpu")


def test_sizes_follow_the_pixels_and_the_fallback_cap_is_kept() -> None:
    per_image = {16: 1000, 64: 4000}  # bytes of an image of 16 and of 64 pixels
    batcher = MicroBatcher(10_000, torch.device("cpu"), lambda start, stop: 1000 * (stop - start))
    done: list[tuple[int, int]] = []
    batcher.run(25, 16, lambda start, stop: done.append((start, stop)))
    assert batcher.bytes_per_pixel == pytest.approx(per_image[16] / 16)
    assert done == [(0, 10), (10, 20), (20, 25)]
    assert batcher.size(9, 64) == 2  # four times the pixels: a quarter of the images

    failures = {"left": 1}

    def flaky(start: int, stop: int) -> None:
        if stop - start > 4 and failures["left"]:
            failures["left"] -= 1
            raise torch.OutOfMemoryError("out of memory")
        done.append((start, stop))

    done.clear()
    batcher.run(12, 16, flaky)  # 10 fails once -> 5 fits; the cap stays for what follows
    assert done == [(0, 5), (5, 10), (10, 12)]
    assert batcher.size(100, 16) == 5


def test_without_budget_a_batch_runs_whole() -> None:
    batcher = MicroBatcher(None, torch.device("cpu"))
    done: list[tuple[int, int]] = []
    batcher.run(7, 100, lambda start, stop: done.append((start, stop)))
    assert done == [(0, 7)] and batcher.bytes_per_pixel is None


def test_estimate_grows_with_the_pixels(inner: SegModel) -> None:
    small = estimate_bytes(inner, torch.rand(1, 3, 32, 32))
    large = estimate_bytes(inner, torch.rand(1, 3, 64, 64))
    assert small > 0
    assert 3.0 < large / small < 4.5
    assert all(p.grad is None for p in inner.parameters())


def test_the_probe_runs_once_per_model(data: Any, inner: SegModel) -> None:
    model = Limited(inner)
    budget = 3 * estimate_bytes(inner, data[0][0][None])
    evaluate(model, data, batch_size=6, device="cpu", max_memory=budget)
    assert model.seen == [1, 3, 3]  # the probe, then two micro-batches of 3
    model.seen.clear()
    evaluate(model, data, batch_size=6, device="cpu", max_memory=budget)
    assert model.seen == [3, 3]  # e.g. the next eps: no second probe
