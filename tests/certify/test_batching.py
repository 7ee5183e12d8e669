"""Certificates do not depend on batching: per-image seeds, batch sizes, micro-batches."""

from __future__ import annotations

from typing import Any

import pytest
import torch

from robustseg.certify import certify, segcertify
from robustseg.engine.microbatch import MicroBatcher
from robustseg.testing.tiny import make_tiny

ARGS = {"sigma": 0.25, "n0": 6, "n": 40, "alpha": 0.05, "radius": [0.0, 0.1]}


def _images(count: int) -> torch.Tensor:
    return torch.rand(count, 3, 20, 24, generator=torch.Generator().manual_seed(9))


def test_batch_sizes_1_and_4_give_the_same_certificates() -> None:
    model, images = make_tiny(seed=1), _images(4)
    ids = [10, 11, 12, 13]
    whole = certify(model, images, **ARGS, sample_ids=ids, seed=3, batch_size=4)
    for size in (1, 7, 46):
        again = certify(model, images, **ARGS, sample_ids=ids, seed=3, batch_size=size)
        assert torch.equal(again.predictions, whole.predictions)
        assert torch.equal(again.counts, whole.counts)
    # One image at a time, with its id, is the same as in the batch.
    for index in range(4):
        alone = certify(model, images[index : index + 1], **ARGS, sample_ids=[ids[index]], seed=3)
        assert torch.equal(alone.predictions[:, 0], whole.predictions[:, index])
        assert torch.equal(alone.majority[0], whole.majority[index])
    # Another seed or other ids draw other noise.
    other = certify(model, images, **ARGS, sample_ids=ids, seed=4, batch_size=4)
    assert not torch.equal(other.counts, whole.counts)


def test_micro_batches_under_max_memory_give_the_same_certificates(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    batchers: list[MicroBatcher] = []

    class Recording(MicroBatcher):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            batchers.append(self)

    monkeypatch.setattr(segcertify, "MicroBatcher", Recording)
    model, images = make_tiny(seed=1), _images(2)
    plain = certify(model, images, **ARGS, sample_ids=[0, 1])
    tight = certify(model, images, **ARGS, sample_ids=[0, 1], max_memory="300KiB")
    assert torch.equal(tight.predictions, plain.predictions)
    assert torch.equal(tight.pvalues, plain.pvalues)
    assert batchers[0].sizes == [46, 46]  # no budget: n0 + n = 46 at once (default batch 64)
    assert 1 < max(batchers[1].sizes) < 10  # the budget splits the batches


def test_sample_ids_default_to_the_batch_index() -> None:
    model, images = make_tiny(seed=1), _images(2)
    default = certify(model, images, **ARGS)
    assert torch.equal(default.counts, certify(model, images, **ARGS, sample_ids=[0, 1]).counts)
