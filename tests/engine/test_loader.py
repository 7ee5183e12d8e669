"""The loaders on images of mixed sizes: batched by size, every item once, dataset order kept."""

from __future__ import annotations

import doctest
import logging
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from batch_rounding import assert_confusions_match
from PIL import Image
from torch.utils.data import Dataset, Subset

from robustseg import DATASETS, DEFENSES
from robustseg.datasets import size_batches
from robustseg.datasets.size_batches import SizeBatchSampler, image_sizes
from robustseg.engine import TrainConfig, build_model, evaluate, train
from robustseg.engine.loaders import count_batches, eval_shard, make_loader, shard_batches
from robustseg.errors import ConfigError, DataError

# Interleaved sizes (as files sorted by name often are): 9 images of 3 sizes.
SIZES = [(32, 48), (48, 32), (40, 40), (32, 48), (32, 48), (48, 32), (40, 40), (32, 48), (48, 32)]


@pytest.fixture(scope="module")
def mixed_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A `folder` dataset of real PNGs at three sizes, masks 0/1."""
    root = tmp_path_factory.mktemp("mixed")
    (root / "images").mkdir()
    (root / "masks").mkdir()
    rng = np.random.default_rng(0)
    for i, (h, w) in enumerate(SIZES):
        Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(
            root / "images" / f"{i:02d}.png"
        )
        mask = np.zeros((h, w), dtype=np.uint8)
        mask[h // 2 :] = 1
        Image.fromarray(mask).save(root / "masks" / f"{i:02d}.png")
    return root


def mixed(root: Path, **kwargs: Any) -> Any:
    return DATASETS.create(
        "folder", root=root, class_names=["obstacle", "free"], image_size="native", **kwargs
    )


def loader(data: Any, **kwargs: Any) -> Any:
    settings = {
        "batch_size": 2,
        "shuffle": False,
        "seed": 0,
        "num_workers": 0,
        "drop_last": False,
        "pin_memory": False,
        **kwargs,
    }
    return make_loader(data, **settings)


def test_the_module_example_runs() -> None:
    result = doctest.testmod(size_batches)
    assert result.attempted > 0 and result.failed == 0


def test_native_sizes_come_from_the_file_headers(mixed_root: Path) -> None:
    data = mixed(mixed_root)
    assert data.item_sizes() == SIZES
    assert [tuple(data[i][0].shape[-2:]) for i in range(len(data))] == SIZES
    assert image_sizes(Subset(data, [2, 0])) == [SIZES[2], SIZES[0]]
    resized = DATASETS.create("folder", root=mixed_root, class_names=["a", "b"], image_size=16)
    assert resized.item_sizes() == [(16, 16)] * len(SIZES)


def test_evaluation_batches_keep_dataset_order(mixed_root: Path) -> None:
    data = mixed(mixed_root)
    seen = []
    for images, masks, index in loader(data, batch_size=4):
        assert len({SIZES[i] for i in index.tolist()}) == 1
        assert images.shape[-2:] == masks.shape[-2:] == SIZES[int(index[0])]
        for k, i in enumerate(index.tolist()):
            assert torch.equal(images[k], data[i][0]) and torch.equal(masks[k], data[i][1])
        seen += index.tolist()
    assert seen == list(range(len(SIZES)))  # in order, each once


@pytest.mark.parametrize("world", [1, 2, 3, 20])
def test_evaluation_shards_are_runs_in_dataset_order(mixed_root: Path, world: int) -> None:
    data = mixed(mixed_root)
    shards = [eval_shard(data, 2, rank=r, world=world) for r in range(world)]
    assert [b for shard in shards for b in shard] == SizeBatchSampler(SIZES, 2).batches()
    assert max(map(len, shards)) - min(map(len, shards)) <= 1
    one_size = DATASETS.create("folder", root=mixed_root, class_names=["a", "b"], image_size=16)
    for rank in range(world):  # one size: the shards of the single-size evaluation
        assert eval_shard(one_size, 2, rank=rank, world=world) == shard_batches(
            len(SIZES), 2, rank=rank, world=world
        )


def test_grouped_batches_hold_every_item_once(mixed_root: Path) -> None:
    data = mixed(mixed_root)
    batches = [b[2].tolist() for b in loader(data, batch_size=4, in_order=False)]
    assert batches == [[0, 3, 4, 7], [1, 5, 8], [2, 6]]  # one batch per size, by first index
    assert len(list(loader(data, batch_size=4))) == 8  # in dataset order: runs of one size


def test_batch_counts(mixed_root: Path) -> None:
    data = mixed(mixed_root)
    for kwargs in ({"shuffle": True, "drop_last": True}, {"shuffle": False, "drop_last": False}):
        assert count_batches(data, batch_size=2, **kwargs) == len(
            list(loader(data, batch_size=2, **kwargs))
        )
    # 4, 3 and 2 images of the three sizes: one full batch of 3 each for two of them, where
    # 9 images of one size would give 3.
    assert count_batches(data, batch_size=3, shuffle=True, drop_last=True) == 2
    same = DATASETS.create("folder", root=mixed_root, class_names=["a", "b"], image_size=16)
    assert count_batches(same, batch_size=2, shuffle=True, drop_last=True) == 4
    assert count_batches(same, batch_size=2, shuffle=False, drop_last=False) == 5


def test_training_batches_are_shuffled_by_seed(mixed_root: Path) -> None:
    data = mixed(mixed_root)

    def order(seed: int, **kwargs: Any) -> list[list[int]]:
        return [b[2].tolist() for b in loader(data, shuffle=True, seed=seed, **kwargs)]

    first = order(0)
    assert first == order(0) and first != order(1)
    assert sorted(i for b in first for i in b) == list(range(len(SIZES)))
    assert all(len({SIZES[i] for i in b}) == 1 for b in first)
    assert first != [sorted(b) for b in sorted(first)]  # not in index order


def test_drop_last_drops_incomplete_batches(caplog: pytest.LogCaptureFixture) -> None:
    sizes = [(8, 8)] * 7 + [(8, 12)] * 2  # sizes of this test only: the warning is said once
    with caplog.at_level(logging.WARNING, logger="robustseg.datasets.size_batches"):
        sampler = SizeBatchSampler(sizes, 3, shuffle=True, drop_last=True, seed=0)
    batches = list(sampler)
    assert all(len(b) == 3 for b in batches) and len(batches) == len(sampler) == 2
    assert {sizes[i] for b in batches for i in b} == {(8, 8)}
    assert "8x12 (2)" in caplog.text  # fewer than a batch: never trained on, said so
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="robustseg.datasets.size_batches"):
        SizeBatchSampler(sizes, 3, shuffle=True, drop_last=True, seed=1)  # the next epoch
    assert "8x12" not in caplog.text  # said once
    orders = set()
    for epoch in range(4):
        sampler.set_epoch(epoch)
        orders.add(str(list(sampler)))
    assert len(orders) > 1  # another order per epoch


def test_drop_last_without_a_full_batch_is_an_error() -> None:
    with pytest.raises(ConfigError, match=r"full batch of 5 images.*3 sizes of fewer"):
        SizeBatchSampler(SIZES, 5, drop_last=True)
    assert len(SizeBatchSampler(SIZES, 5)) == 8  # without drop_last every item is kept


def test_sampler_arguments_are_checked() -> None:
    with pytest.raises(ConfigError, match="`batch_size`"):
        SizeBatchSampler(SIZES, 0)
    with pytest.raises(ConfigError, match="`shuffle`"):
        SizeBatchSampler(SIZES, 2, shuffle="yes")  # type: ignore[arg-type]


class _NoSizes(Dataset[tuple[torch.Tensor, torch.Tensor]]):
    """A plain dataset of two sizes that cannot tell its sizes without loading."""

    def __len__(self) -> int:
        return 3

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        side = 8 if index < 2 else 12
        return torch.zeros(3, side, side), torch.zeros(side, side, dtype=torch.int64)


def test_a_mixed_batch_names_its_items() -> None:
    with pytest.raises(DataError, match=r"dataset item 0 is 8x8 and item 2 is 12x12"):
        list(loader(_NoSizes(), batch_size=3))


def test_evaluate_scores_each_image_at_its_own_size(mixed_root: Path) -> None:
    data = mixed(mixed_root)
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0).eval()
    result = evaluate(model, data, batch_size=4, device="cpu", progress=False)
    assert result.n_images == len(SIZES)
    for i in (0, 2, 8):  # each image alone gives the same per-image matrix, in dataset order
        alone = evaluate(model, Subset(data, [i]), batch_size=1, device="cpu", progress=False)
        assert_confusions_match(result.per_image_confusion[i : i + 1], alone.per_image_confusion)
    pixels = result.per_image_confusion.sum(dim=(1, 2)).tolist()
    assert pixels == [h * w for h, w in SIZES]


def test_training_on_mixed_sizes(mixed_root: Path) -> None:
    data = mixed(mixed_root, augment=True)
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    config = TrainConfig(epochs=1, batch_size=2, lr=0.01, seed=0, progress=False)
    result = train(model, DEFENSES.create("none"), data, config=config)
    assert result.history and np.isfinite(result.history[-1]["train"]["total"])
