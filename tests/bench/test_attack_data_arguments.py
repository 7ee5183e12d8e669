"""Bench and CLI attacks get the test data's ignore index and free class: a patch is placed
on the data's free class and a named goal aims at it, on multi-class data too."""

from __future__ import annotations

from pathlib import Path

import pytest

from robustseg import DATASETS
from robustseg.attacks.creation import create_attack, data_arguments
from robustseg.attacks.for_dataset import attack_for
from robustseg.bench.components import ComponentSpec

CAMVID = Path(__file__).resolve().parents[3] / "shared" / "data" / "camvid"


@pytest.fixture(scope="module")
def multiclass():
    if not (CAMVID / "test").is_dir():
        pytest.skip(f"CamVid not found at {CAMVID}")
    return DATASETS.create("camvid", root=str(CAMVID), split="test", mode="multiclass")


def test_data_arguments_fill_what_the_attack_takes_and_args_do_not_set() -> None:
    data = DATASETS.create("synthetic-indoor", split="test", image_size=32, num_items=1)
    assert data_arguments("pgd", data, {}) == {"ignore_index": 255, "free_class": 1}
    assert data_arguments("pgd", data, {"free_class": 0}) == {"ignore_index": 255}


def test_the_multiclass_free_class_reaches_bench_and_cli_attacks(multiclass) -> None:
    road = multiclass.free_class
    assert road not in (None, 1)  # the case that was wrong: class 1 is not the road
    patch = create_attack(
        ComponentSpec("patch", {"target": "free-to-obstacle"}), data=multiclass, seed=0, area=0.05
    )
    assert patch.free_class == road and patch.ignore_index == multiclass.ignore_index
    pgd = create_attack(ComponentSpec("pgd", {"free_class": 0}), eps=0.01, data=multiclass, seed=0)
    assert pgd.free_class == 0  # the config's own value wins
    assert attack_for("patch", multiclass, eps=0.01).free_class == road
    assert attack_for("pgd", multiclass, eps=0.01, target="obstacle-to-free").free_class == road
