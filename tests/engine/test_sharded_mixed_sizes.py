"""Sharded evaluation (gloo, 2 processes) of a dataset of mixed image sizes is exact."""

from __future__ import annotations

from typing import Any

import pytest
import torch
from batch_rounding import assert_confusions_match
from test_distributed import bn_model, run_ranks
from torch.utils.data import Dataset

from robustseg.engine import evaluate
from robustseg.engine.loaders import eval_shard

SIZES = [(32, 32), (32, 32), (24, 40), (24, 40), (24, 40), (32, 32), (16, 48)]


class MixedSquares(Dataset[tuple[torch.Tensor, torch.Tensor]]):
    """Seeded random images of the sizes in ``SIZES``; the label follows the red channel."""

    num_classes = 2
    class_names = ("low", "high")
    ignore_index = 255
    free_class = None

    def __init__(self) -> None:
        generator = torch.Generator().manual_seed(0)
        self.images = [torch.rand(3, h, w, generator=generator) for h, w in SIZES]
        self.masks = [(image[0] > 0.5).long() for image in self.images]

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.images[index], self.masks[index]

    def item_sizes(self) -> list[tuple[int, int]]:
        return list(SIZES)

    def describe(self) -> dict[str, Any]:
        return {"class": "MixedSquares", "num_items": len(self)}


def _mixed_eval(rank: int) -> dict[str, Any]:
    result = evaluate(bn_model(), MixedSquares(), batch_size=2, device="cpu")
    shard = eval_shard(MixedSquares(), 2, rank=rank, world=2)
    return {"per_image": result.per_image_confusion, "shard": shard}


@pytest.mark.slow  # separate processes: seconds each (daily runs stay short)
def test_sharded_evaluation_of_mixed_sizes_is_exact() -> None:
    ranks = run_ranks(_mixed_eval)
    whole = evaluate(bn_model(), MixedSquares(), batch_size=2, device="cpu")
    assert whole.n_images == len(SIZES)
    # Each rank's batches hold one size each; together, in rank order, the dataset in order.
    shards = [r["shard"] for r in ranks]
    assert all(len({SIZES[i] for i in batch}) == 1 for shard in shards for batch in shard)
    assert [i for shard in shards for batch in shard for i in batch] == list(range(len(SIZES)))
    for result in ranks:
        assert_confusions_match(result["per_image"], whole.per_image_confusion)
