"""Bad arguments and bad inputs: clear errors naming what is wrong."""

from __future__ import annotations

from typing import Any

import pytest
import torch
from attack_helpers import NUM_CLASSES, make_batch, make_tiny, require_torchattacks
from torch import nn

from robustseg import ATTACKS
from robustseg.errors import AttackError, ConfigError, UnknownNameError

NATIVE = ["fgsm", "pgd", "bim", "segpgd", "cospgd", "apgd", "sea"]


@pytest.mark.parametrize("name", NATIVE)
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"eps": -0.1}, r"Expected argument `eps` to be a float in \[0, 1\], but got -0.1"),
        ({"eps": 1.5}, r"`eps` to be a float in \[0, 1\], but got 1.5"),
        ({"eps": float("nan")}, r"`eps` to be a finite float"),
        ({"eps": "0.1"}, r"`eps` to be a float"),
        ({"norm": "l3"}, r"`norm`"),
        ({"seed": 1.5}, r"`seed`"),
        ({"targeted": "nope"}, r"`targeted`"),  # "yes" is a strict bool (parse_bool)
        ({"target": "obstacle-to-fre"}, r"Did you mean 'obstacle-to-free'"),
        ({"target": torch.zeros(1, 4, 4)}, r"`target`"),
        ({"free_class": -1}, r"`free_class`"),
    ],
)
def test_common_arguments(name: str, kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        ATTACKS.create(name, **kwargs)


@pytest.mark.parametrize("name", ["pgd", "bim", "segpgd", "cospgd"])
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"steps": 0}, r"Expected argument `steps` to be an int >= 1, but got 0"),
        ({"steps": 2.0}, r"`steps` to be an int"),
        ({"alpha": 0.0}, r"`alpha` to be a finite float > 0"),
        ({"alpha": -1.0}, r"`alpha`"),
        ({"alpha": float("inf")}, r"`alpha`"),
    ],
)
def test_iterative_arguments(name: str, kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        ATTACKS.create(name, **kwargs)


def test_pgd_only_arguments() -> None:
    with pytest.raises(ConfigError, match=r"`restarts` to be an int >= 1, but got 0"):
        ATTACKS.create("pgd", restarts=0)
    with pytest.raises(UnknownNameError, match=r"Unknown attack loss 'segpdg'"):
        ATTACKS.create("pgd", loss="segpdg")
    with pytest.raises(ConfigError, match=r"`loss`"):
        ATTACKS.create("pgd", loss=3)
    with pytest.raises(ConfigError, match=r"Unknown argument `step` .* Did you mean `steps`"):
        ATTACKS.create("pgd", step=3)
    with pytest.raises(ConfigError, match=r"`norm`"):
        ATTACKS.create("fgsm", norm="l2")


def test_l2_eps_may_exceed_one() -> None:
    assert ATTACKS.create("pgd", norm="l2", eps=3.0).eps == 3.0
    with pytest.raises(ConfigError, match=r"`eps` to be a float >= 0"):
        ATTACKS.create("pgd", norm="l2", eps=-1.0)


@pytest.mark.parametrize("name", [*NATIVE, "ta:PGD"])
def test_bad_inputs(name: str) -> None:
    if name.startswith("ta:"):
        require_torchattacks()
    attack = ATTACKS.create(name, eps=0.03)
    model = make_tiny()
    images, labels = make_batch(2)
    with pytest.raises(ConfigError, match=r"`images` in pixel space \[0, 1\]"):
        attack(model, images * 255, labels)
    with pytest.raises(ConfigError, match=r"`images` of shape \[B, 3, H, W\]"):
        attack(model, images[:, :1], labels)
    with pytest.raises(ConfigError, match=r"`images` without NaN"):
        attack(model, images.clone().fill_(float("nan")), labels)
    with pytest.raises(ConfigError, match=r"`labels` with batch size 2 \(as `images`\), but got 1"):
        attack(model, images, labels[:1])
    with pytest.raises(ConfigError, match=r"`labels` of spatial size \[40, 56\]"):
        attack(model, images, labels[:, :-1])
    with pytest.raises(ConfigError, match=r"`labels` of shape \[B, H, W\]"):
        attack(model, images, labels[:, None])
    with pytest.raises(ConfigError, match=r"`labels` to be an integer"):
        attack(model, images, labels.float())
    with pytest.raises(ConfigError, match=r"`sample_ids` with one id per image"):
        attack(model, images, labels, sample_ids=[1])
    with pytest.raises(ConfigError, match=r"`model` to be a torch.nn.Module"):
        attack(lambda x: x, images, labels)


@pytest.mark.parametrize("name", [*NATIVE, "ta:PGD"])
def test_label_values_checked_after_first_forward(name: str) -> None:
    if name.startswith("ta:"):
        require_torchattacks()
    attack = ATTACKS.create(name, eps=0.03)
    images, labels = make_batch(2)
    labels[0, 5, 5] = NUM_CLASSES
    labels[1, 6, 6] = 7
    with pytest.raises(ConfigError, match=r"`labels` values in \[0, 3\) .* found \[3, 7\]"):
        attack(make_tiny(), images, labels)
    labels[0, 5, 5] = -1
    labels[1, 6, 6] = 0
    with pytest.raises(ConfigError, match=r"found \[-1\]"):
        attack(make_tiny(), images, labels)


class _Broken(nn.Module):
    def __init__(self, value: float | None) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, NUM_CLASSES, 1)
        self.value = value

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv(x)
        if self.value is None:
            return out * float("nan")
        return out * 0 + self.value


@pytest.mark.parametrize("name", [*NATIVE, "ta:PGD"])
def test_nan_and_constant_logits(name: str) -> None:
    if name.startswith("ta:"):
        require_torchattacks()
    attack = ATTACKS.create(name, eps=0.03)
    images, labels = make_batch(1)
    with pytest.raises(AttackError, match="model output is NaN"):
        attack(_Broken(None), images, labels)
    with pytest.raises(AttackError, match="model outputs constant logits; gradients are zero"):
        attack(_Broken(0.5), images, labels)


def test_non_dense_model_output() -> None:
    class Classifier(nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x.mean(dim=(2, 3))

    images, labels = make_batch(1)
    with pytest.raises(AttackError, match=r"logits \[B, C, H, W\]"):
        ATTACKS.create("pgd")(Classifier(), images, labels)


def test_target_errors() -> None:
    images, labels = make_batch(2)
    model = make_tiny()
    with pytest.raises(ConfigError, match="needs a target"):
        ATTACKS.create("pgd", targeted=True)(model, images, labels)
    with pytest.raises(ConfigError, match="`target_mask` for the untargeted attack"):
        ATTACKS.create("pgd")(model, images, labels, target_mask=labels)
    with pytest.raises(ConfigError, match=r"`target_mask` with batch size 2"):
        ATTACKS.create("pgd", targeted=True)(model, images, labels, target_mask=labels[:1])
    bad = labels.clone()
    bad[0, 10, 10] = 9
    with pytest.raises(ConfigError, match=r"`target_mask` values in \[0, 3\)"):
        ATTACKS.create("pgd", targeted=True)(model, images, labels, target_mask=bad)
