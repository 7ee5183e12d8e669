"""Attacks set up for a dataset (attacks.for_dataset), as eval and attack build them."""

from __future__ import annotations

from typing import Any

import pytest
import torch

from robustseg import ATTACKS, DATASETS
from robustseg.attacks.for_dataset import attack_for, check_attack_name
from robustseg.errors import ConfigError, UnknownNameError


@pytest.fixture(scope="module")
def data() -> Any:
    return DATASETS.create("synthetic-indoor", split="test", image_size=16, num_items=2)


def test_seed_ignore_index_and_steps_are_filled_in(data: Any) -> None:
    attack = attack_for("pgd", data, eps=0.02, seed=7, steps=2, args={"norm": "l2"})
    described = attack.describe()
    assert described["eps"] == 0.02 and described["seed"] == 7 and described["steps"] == 2
    assert described["norm"] == "l2" and described["ignore_index"] == data.ignore_index
    assert not described["targeted"]


def test_named_goal_gets_the_free_class(data: Any) -> None:
    attack = attack_for("segpgd", data, eps=0.02, target="obstacle-to-free")
    assert attack.describe()["target"] == "obstacle-to-free"
    assert attack.describe()["free_class"] == data.free_class


def test_dedicated_arguments_are_refused_inside_args(data: Any) -> None:
    for key, value in (("eps", 0.5), ("steps", 3), ("seed", 1), ("target", "free-to-obstacle")):
        with pytest.raises(ConfigError, match=f"`{key}` as its own argument"):
            attack_for("pgd", data, eps=0.01, args={key: value})


def test_plugin_attack_without_seed_or_ignore_index(data: Any) -> None:
    class Shift:
        """Adds eps everywhere (takes neither seed nor ignore_index)."""

        name = "shift"

        def __init__(self, eps: float) -> None:
            self.eps = eps

        def __call__(self, model: Any, images: torch.Tensor, labels: Any, **_: Any) -> Any:
            return (images + self.eps).clamp(0, 1)

    with ATTACKS.scope():
        ATTACKS.register("shift-fixture")(Shift)
        attack = attack_for("shift-fixture", data, eps=0.1, seed=3)
    assert isinstance(attack, Shift) and attack.eps == 0.1


def test_check_attack_name() -> None:
    check_attack_name("pgd")
    with pytest.raises(UnknownNameError, match="pgd"):
        check_attack_name("pdg")
    with pytest.raises(ConfigError, match="does not work on dense segmentation logits"):
        check_attack_name("ta:APGD")
