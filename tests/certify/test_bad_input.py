"""Bad input to the certifier: one clear error naming the key (robustseg.certify)."""

from __future__ import annotations

from typing import Any

import pytest
import torch
import torch.nn.functional as F
from certify_models import Constant

from robustseg import CERTIFIERS
from robustseg.certify import certify
from robustseg.errors import ConfigError, UnknownNameError
from robustseg.models.base import SegModel
from robustseg.testing.tiny import make_tiny

IMAGES = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(0))
GOOD: dict[str, Any] = {"sigma": 0.25, "n0": 4, "n": 32, "alpha": 0.01, "radius": 0.0}


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("sigma", 0.0),
        ("sigma", -0.25),
        ("sigma", float("nan")),
        ("n0", 0),
        ("n", 0),
        ("n", 2.5),
        ("alpha", 0.0),
        ("alpha", 1.0),
        ("alpha", -0.1),
        ("alpha", 1.5),
        ("radius", -0.1),
        ("radius", [0.0, -0.5]),
        ("radius", []),
        ("radius", "0.25"),
    ],
)
def test_a_bad_argument_is_one_error_naming_it(key: str, value: Any) -> None:
    with pytest.raises(ConfigError, match=f"`{key}`"):
        certify(Constant().eval(), IMAGES, **{**GOOD, key: value})


def test_the_registry_checks_the_same_keys() -> None:
    with pytest.raises(ConfigError, match="`alpha`"):
        CERTIFIERS.create("segcertify", alpha=1.0)
    with pytest.raises(ConfigError, match="`n0`"):
        CERTIFIERS.create("segcertify", n0=0)


def test_an_unknown_correction_suggests_holm() -> None:
    with pytest.raises(UnknownNameError, match=r"Unknown correction 'hollm'\. Did you mean 'holm'"):
        certify(Constant().eval(), IMAGES, **GOOD, correction="hollm")


def test_a_model_in_train_mode_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"eval mode.*train mode") as info:
        certify(make_tiny().train(), IMAGES, **GOOD)
    assert "model.eval()" in (info.value.hint or "")


class WithDropout(SegModel):
    def __init__(self) -> None:
        super().__init__(num_classes=2)
        self.conv = torch.nn.Conv2d(3, 2, 1)
        self.dropout = torch.nn.Dropout(0.5)

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.conv(x_normalized))


class OwnNoise(SegModel):
    """Eval mode everywhere, but dropout applied regardless (MC dropout)."""

    def __init__(self) -> None:
        super().__init__(num_classes=2)
        self.conv = torch.nn.Conv2d(3, 2, 1)

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        return F.dropout(self.conv(x_normalized), p=0.5, training=True)


def test_active_dropout_is_refused_naming_the_module() -> None:
    model = WithDropout().eval()
    model.dropout.train()
    with pytest.raises(ConfigError, match="'dropout' \\(Dropout\\) is in train mode"):
        certify(model, IMAGES, **GOOD)


def test_a_model_with_randomness_of_its_own_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"deterministic.*randomness of its own"):
        certify(OwnNoise().eval(), IMAGES, **GOOD)


def test_bad_images_ids_and_batch_sizes_are_refused() -> None:
    model = Constant().eval()
    with pytest.raises(ConfigError, match="pixel space"):
        certify(model, IMAGES * 3, **GOOD)
    with pytest.raises(ConfigError, match="sample_ids"):
        certify(model, IMAGES, **GOOD, sample_ids=[1, 2])
    with pytest.raises(ConfigError, match="`batch_size`"):
        certify(model, IMAGES, **GOOD, batch_size=0)
    with pytest.raises(ConfigError, match="`max_memory`"):
        certify(model, IMAGES, **GOOD, max_memory="lots")
    with pytest.raises(ConfigError, match="`seed`"):
        certify(model, IMAGES, **GOOD, seed=1.5)  # type: ignore[arg-type]


def test_several_radii_need_at_to_pick_one() -> None:
    result = certify(Constant().eval(), IMAGES, **{**GOOD, "radius": [0.0, 0.1]})
    with pytest.raises(ConfigError, match="2 radii"):
        _ = result.prediction
    assert result.at(0.1).prediction.shape == (1, 32, 32)
    with pytest.raises(ConfigError, match=r"one of \[0\.0, 0\.1\]"):
        result.at(0.2)
