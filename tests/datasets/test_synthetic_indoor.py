"""synthetic-indoor: contract, determinism, splits, and that the scenes are not trivial."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch

from robustseg import DATASETS
from robustseg.datasets import SyntheticIndoor
from robustseg.errors import ConfigError

SIZE = 48
N = 16


@pytest.fixture(scope="module")
def train_items() -> tuple[SyntheticIndoor, list[tuple[torch.Tensor, torch.Tensor]]]:
    data = DATASETS.create("synthetic-indoor", split="train", num_items=N, image_size=SIZE)
    return data, [data[i] for i in range(N)]


@pytest.fixture(scope="module")
def test_items() -> tuple[SyntheticIndoor, list[tuple[torch.Tensor, torch.Tensor]]]:
    data = DATASETS.create("synthetic-indoor", split="test", num_items=N, image_size=SIZE)
    return data, [data[i] for i in range(N)]


def test_items_honour_the_contract(train_items, test_items) -> None:
    for data, items in (train_items, test_items):
        assert isinstance(data, SyntheticIndoor) and len(data) == N
        assert data.class_names == ("obstacle", "free") and data.num_classes == 2
        assert data.free_class == 1 and data.ignore_index == 255
        for image, mask in items:
            assert image.shape == (3, SIZE, SIZE) and image.dtype == torch.float32
            assert mask.shape == (SIZE, SIZE) and mask.dtype == torch.int64
            assert float(image.min()) >= 0.0 and float(image.max()) <= 1.0
            assert set(mask.unique().tolist()) <= {0, 1}
            assert image.is_contiguous() and mask.is_contiguous()


def test_default_lengths_and_splits() -> None:
    lengths = {s: len(SyntheticIndoor(s)) for s in ("train", "val", "test")}
    assert lengths == {"train": 256, "val": 64, "test": 128}
    with pytest.raises(ConfigError, match="Unknown split 'dev'"):
        SyntheticIndoor("dev")


def test_deterministic_from_seed_and_index(train_items) -> None:
    data, items = train_items
    again = SyntheticIndoor("train", num_items=N, image_size=SIZE)
    for i in (0, 5):
        assert torch.equal(data[i][0], items[i][0]) and torch.equal(data[i][1], items[i][1])
        assert torch.equal(again[i][0], items[i][0]) and torch.equal(again[i][1], items[i][1])
    assert torch.equal(data[-1][0], items[-1][0])
    other_seed = SyntheticIndoor("train", num_items=N, image_size=SIZE, seed=1)
    val = SyntheticIndoor("val", num_items=N, image_size=SIZE)
    for i in range(3):
        assert not torch.equal(other_seed[i][0], items[i][0])
        assert not torch.equal(val[i][0], items[i][0])
    assert not torch.equal(items[0][0], items[1][0])
    with pytest.raises(IndexError):
        data[N]


def test_any_resolution_and_cache() -> None:
    data = SyntheticIndoor("test", num_items=2, image_size=(24, 40), cache=True)
    image, mask = data[1]
    assert image.shape == (3, 24, 40) and mask.shape == (24, 40)
    image.zero_()  # callers may modify items: the cache is not affected
    again, _ = data[1]
    assert float(again.max()) > 0.0
    with pytest.raises(ConfigError, match="num_items"):
        SyntheticIndoor(num_items=0)
    with pytest.raises(ConfigError, match="image_size"):
        SyntheticIndoor(image_size=None)  # type: ignore[arg-type]


def test_augmentation_per_epoch_keeps_masks_binary() -> None:
    data = SyntheticIndoor("train", num_items=3, image_size=SIZE, augment=True)
    plain = SyntheticIndoor("train", num_items=3, image_size=SIZE)
    first = [data[i] for i in range(3)]
    assert all(torch.equal(data[i][0], first[i][0]) for i in range(3))  # same epoch: same
    data.set_epoch(1)
    second = [data[i] for i in range(3)]
    assert any(not torch.equal(a[0], b[0]) for a, b in zip(first, second, strict=True))
    for (image, mask), (raw, _) in zip(second, [plain[i] for i in range(3)], strict=True):
        assert image.shape == raw.shape and set(mask.unique().tolist()) <= {0, 1}
    with pytest.raises(ConfigError, match="epoch"):
        data.set_epoch(-1)


def test_scenes_are_not_trivial(train_items, test_items) -> None:
    (_, train), (_, test) = train_items, test_items
    free = np.array([float(m.float().mean()) for _, m in train + test])
    assert free.std() > 0.05 and free.min() > 0.02 and free.max() < 0.98
    assert all(set(m.unique().tolist()) == {0, 1} for _, m in test)
    # Colour alone does not separate free space: a nearest-mean colour classifier fitted
    # on the train items stays far from perfect on the test items.
    pixels = torch.cat([im.permute(1, 2, 0).reshape(-1, 3) for im, _ in train]).numpy()
    labels = torch.cat([m.reshape(-1) for _, m in train]).numpy()
    means = np.stack([pixels[labels == c].mean(0) for c in (0, 1)])
    confusion = np.zeros((2, 2))
    for image, mask in test:
        x = image.permute(1, 2, 0).reshape(-1, 3).numpy()
        pred = ((x[:, None, :] - means[None]) ** 2).sum(-1).argmin(1)
        np.add.at(confusion, (mask.reshape(-1).numpy(), pred), 1)
    iou = np.diag(confusion) / (confusion.sum(0) + confusion.sum(1) - np.diag(confusion))
    assert iou.mean() < 0.8


def test_challenging_scenes_block_the_path_more(train_items, test_items) -> None:
    (train_data, train), (test_data, test) = train_items, test_items
    h, w = SIZE, SIZE

    def blocked(items):  # not-free share of the lower-central region (the path ahead)
        return np.mean(
            [1.0 - float(m[h // 2 :, w // 3 : 2 * w // 3].float().mean()) for _, m in items]
        )

    assert blocked(test) > 1.5 * blocked(train)
    train_path = [train_data.scene_info(i).in_path for i in range(N)]
    test_info = [test_data.scene_info(i) for i in range(N)]
    assert sum(train_path) == 0
    assert np.mean([info.in_path >= 1 for info in test_info]) > 0.8
    assert np.mean([len(i.obstacles) for i in test_info]) > 2.0
    assert sum("person" in info.obstacles for info in test_info) >= N // 4


def test_render_time_is_small() -> None:
    data = SyntheticIndoor("test", num_items=6, image_size=128)
    data[0]  # warm up the noise textures
    start = time.perf_counter()
    for i in range(1, 6):
        data[i]
    per_item = (time.perf_counter() - start) / 5
    assert per_item < 0.25  # about 10 ms on an idle core; loose for busy CI machines


def test_describe_is_json_and_changes_with_options() -> None:
    base = SyntheticIndoor("train", num_items=4, image_size=32).describe()
    json.dumps(base)
    assert base["generator"].startswith("synthetic-indoor/")
    assert base["num_items"] == 4 and base["image_size"] == [32, 32] and base["seed"] == 0
    assert SyntheticIndoor("train", num_items=4, image_size=32, seed=2).describe() != base
    assert SyntheticIndoor("train", num_items=4, image_size=32, augment=True).describe() != base


# The renderer's output for a few items, pinned: a change to it must bump
# SyntheticIndoor.GENERATOR_VERSION (part of every cache key) and update these. The scene
# draws come from seeded generators and are pinned exactly; the rendered pixels go through
# float kernels (numpy's vectorised exp/sin/sqrt) whose last bits differ between processors,
# so they are pinned as each item's mask class counts (to a few boundary pixels) and image
# channel means (to 1e-4): far tighter than any change of the renderer, looser than rounding.
SCENES_DIGEST = "edee1179b3f9eb7e2be7a21dd85d65d3eb5a9be664655a6aa2faf7d6a683c611"
RENDER_VERSION = 1
#: Per item, in split / size / index order: (obstacle, free) pixels, RGB means, ignored pixels.
RENDERED = [
    ((1676, 2420), (0.38436, 0.42415, 0.43762), 0),
    ((2305, 1791), (0.5444, 0.5256, 0.43923), 0),
    ((2163, 1933), (0.56478, 0.48251, 0.45496), 0),
    ((2822, 1274), (0.54995, 0.48643, 0.53329), 0),
    ((2223, 1873), (0.41781, 0.40472, 0.4161), 0),
    ((2164, 1932), (0.43115, 0.42366, 0.41457), 0),
    ((1373, 2467), (0.38116, 0.41838, 0.4316), 0),
    ((2250, 1590), (0.50865, 0.49499, 0.41789), 0),
    ((2116, 1724), (0.55905, 0.47428, 0.44735), 0),
    ((2953, 887), (0.55864, 0.47558, 0.54002), 0),
    ((2220, 1620), (0.43841, 0.41238, 0.42262), 0),
    ((2061, 1779), (0.41604, 0.40873, 0.39629), 0),
    ((2031, 2065), (0.47005, 0.54562, 0.45657), 0),
    ((2376, 1720), (0.50957, 0.45866, 0.3705), 0),
    ((2286, 1810), (0.55935, 0.54495, 0.47392), 0),
    ((2355, 1741), (0.55008, 0.48879, 0.58253), 0),
    ((2135, 1961), (0.52526, 0.49616, 0.49133), 0),
    ((2472, 1624), (0.37791, 0.4064, 0.39225), 0),
    ((1923, 1917), (0.45803, 0.53362, 0.44486), 0),
    ((2417, 1423), (0.4995, 0.46016, 0.36675), 0),
    ((2227, 1613), (0.55656, 0.54015, 0.46993), 0),
    ((2370, 1470), (0.55223, 0.48949, 0.58565), 0),
    ((2087, 1753), (0.52306, 0.4951, 0.49208), 0),
    ((2519, 1321), (0.36885, 0.38364, 0.37835), 0),
    ((2236, 1860), (0.52706, 0.53982, 0.50674), 0),
    ((1811, 2285), (0.42729, 0.48827, 0.50675), 0),
    ((1871, 2225), (0.35775, 0.41535, 0.50489), 0),
    ((2399, 1697), (0.5482, 0.5386, 0.49863), 0),
    ((2430, 1666), (0.43457, 0.45289, 0.40346), 0),
    ((2262, 1834), (0.46355, 0.45652, 0.49946), 0),
    ((2181, 1659), (0.52194, 0.53752, 0.50378), 0),
    ((1570, 2270), (0.44368, 0.5025, 0.53112), 0),
    ((1662, 2178), (0.39155, 0.42739, 0.56008), 0),
    ((2441, 1399), (0.54084, 0.53896, 0.50726), 0),
    ((2496, 1344), (0.43065, 0.4437, 0.39974), 0),
    ((2187, 1653), (0.47099, 0.4618, 0.50418), 0),
]


def test_rendered_scenes_are_pinned() -> None:
    import hashlib

    digest = hashlib.sha256()
    rendered = []
    for split in ("train", "val", "test"):
        for size in (64, (48, 80)):
            data = DATASETS.create(
                "synthetic-indoor", split=split, num_items=6, image_size=size, seed=3
            )
            for i in range(len(data)):
                image, mask = data[i]
                labelled = mask[mask != 255]
                counts = tuple(torch.bincount(labelled, minlength=2).tolist())
                means = tuple(image.double().mean(dim=(1, 2)).tolist())
                rendered.append((counts, means, int((mask == 255).sum())))
                digest.update(repr(data.scene_info(i)).encode())
    assert SyntheticIndoor.GENERATOR_VERSION == RENDER_VERSION, "update the pinned values too"
    assert digest.hexdigest() == SCENES_DIGEST, "the scene draws changed: bump GENERATOR_VERSION"
    assert len(rendered) == len(RENDERED)
    for k, ((counts, means, ignored), (want_counts, want_means, want_ignored)) in enumerate(
        zip(rendered, RENDERED, strict=True)
    ):
        message = f"item {k}: the renderer changed: bump GENERATOR_VERSION"
        assert all(abs(a - b) <= 3 for a, b in zip(counts, want_counts, strict=True)), message
        assert abs(ignored - want_ignored) <= 3, message
        assert means == pytest.approx(want_means, abs=1e-4), message


def test_renderer_lives_in_datasets_synthetic() -> None:
    from robustseg.datasets import synthetic

    assert DATASETS.get("synthetic-indoor") is synthetic.SyntheticIndoor is SyntheticIndoor
    assert SyntheticIndoor.__module__ == "robustseg.datasets.synthetic.indoor"
