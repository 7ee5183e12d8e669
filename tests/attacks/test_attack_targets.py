"""Targeted attacks: named free-space goals and target masks."""

from __future__ import annotations

import pytest
import torch
from attack_helpers import create_attack, make_batch, make_tiny, require_torchattacks

from robustseg import ATTACKS
from robustseg.attacks.targets import TARGET_GOALS, make_target
from robustseg.errors import ConfigError

FREE = 1


def test_obstacle_to_free_mask() -> None:
    labels = torch.tensor([[[0, 1, 2, 255], [1, 1, 0, 2]]])
    target = make_target("obstacle-to-free", labels, free_class=FREE, ignore_index=255)
    assert target.tolist() == [[[1, 255, 1, 255], [255, 255, 1, 1]]]


def test_free_to_obstacle_mask() -> None:
    labels = torch.tensor([[[0, 1, 2, 255]]])
    target = make_target("free-to-obstacle", labels, free_class=FREE, ignore_index=255)
    assert target.tolist() == [[[255, 0, 255, 255]]]
    # With free space as class 0, "the first non-free class" is 1.
    target0 = make_target("free-to-obstacle", labels, free_class=0, ignore_index=255)
    assert target0.tolist() == [[[1, 255, 255, 255]]]


def test_unknown_goal() -> None:
    with pytest.raises(ConfigError, match="Unknown target goal 'free'"):
        make_target("free", torch.zeros(1, 2, 2, dtype=torch.long), free_class=1, ignore_index=255)
    assert set(TARGET_GOALS) == {"obstacle-to-free", "free-to-obstacle"}


def _success(model: torch.nn.Module, images: torch.Tensor, target: torch.Tensor) -> float:
    with torch.no_grad():
        pred = model(images).argmax(1)
    valid = target != 255
    return float((pred == target)[valid].float().mean())


def _free_space_batch() -> tuple[torch.Tensor, torch.Tensor]:
    images, labels = make_batch(2, seed=12)
    labels = (labels > 0).long()  # two classes: 0 obstacle, 1 free
    labels[:, :4, :4] = 255
    return images, labels


TARGETED = ["fgsm", "pgd", "bim", "segpgd", "cospgd", "ta:PGD", "ta:FGSM"]


@pytest.mark.parametrize("name", TARGETED)
@pytest.mark.parametrize("goal", list(TARGET_GOALS))
def test_named_goal_moves_predictions_to_target(name: str, goal: str) -> None:
    model = make_tiny(seed=5, num_classes=2)
    images, labels = _free_space_batch()
    attack = create_attack(name, eps=0.1, target=goal, free_class=FREE)
    assert attack.targeted
    adv = attack(model, images, labels)
    target = make_target(goal, labels, free_class=FREE, ignore_index=255)
    assert _success(model, adv, target) > _success(model, images, target)


@pytest.mark.parametrize("name", ["pgd", "segpgd", "cospgd"])
def test_target_mask_at_call_overrides(name: str) -> None:
    model = make_tiny(seed=6)
    images, labels = make_batch(2, seed=13)
    target = torch.full_like(labels, 255)
    target[:, 8:32, 8:48] = 2
    attack = create_attack(name, eps=0.1, targeted=True, target="obstacle-to-free")
    adv = attack(model, images, labels, target_mask=target)
    assert _success(model, adv, target) > _success(model, images, target) + 0.1
    untargeted = create_attack(name, eps=0.1)(model, images, labels)
    assert _success(model, adv, target) > _success(model, untargeted, target)


def test_mask_target_at_construction_and_describe() -> None:
    model = make_tiny(seed=6)
    images, labels = make_batch(2, seed=13)
    target = torch.full_like(labels, 255)
    target[:, 8:32, 8:48] = 0
    attack = ATTACKS.create("pgd", eps=0.1, steps=5, target=target)
    adv = attack(model, images, labels)
    assert _success(model, adv, target) > _success(model, images, target)
    described = attack.describe()
    assert described["targeted"] is True
    assert described["target"]["mask_shape"] == [2, 40, 56]
    assert len(described["target"]["sha1"]) == 40


def test_no_target_pixels_returns_input() -> None:
    model = make_tiny(seed=5, num_classes=2)
    images, _ = make_batch(1)
    labels = torch.ones(1, 40, 56, dtype=torch.long)  # all free: nothing to turn free
    adv = ATTACKS.create("pgd", target="obstacle-to-free")(model, images, labels)
    assert torch.equal(adv, images)


@pytest.mark.parametrize("name", ["ta:TPGD", "ta:PIFGSM"])
def test_torchattacks_without_targeted_mode(name: str) -> None:
    require_torchattacks()
    images, labels = _free_space_batch()
    attack = ATTACKS.create(name, target="obstacle-to-free")
    with pytest.raises(ConfigError, match="has no targeted mode"):
        attack(make_tiny(num_classes=2), images, labels)
