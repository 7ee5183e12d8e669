"""mIoU per corruption and severity (robustseg.corruptions.evaluate)."""

from __future__ import annotations

import math
from typing import Any

import pytest
import torch

from robustseg import DATASETS
from robustseg.corruptions import CORRUPTIONS, evaluate_corruptions
from robustseg.corruptions.evaluate import CorruptedImages
from robustseg.engine import build_model, evaluate
from robustseg.errors import ConfigError, UnknownNameError


@pytest.fixture(scope="module")
def data() -> Any:
    return DATASETS.create("synthetic-indoor", split="test", image_size=32, num_items=4, seed=1)


@pytest.fixture(scope="module")
def model() -> Any:
    return build_model("segformer", variant="tiny", num_classes=2, seed=0).eval()


def test_two_corruptions_two_severities(data: Any, model: Any) -> None:
    names = ["gaussian_noise", "robot:low-light"]
    res = evaluate_corruptions(model, data, names, [1, 5], batch_size=3, device="cpu", seed=0)
    assert set(res.results) == set(names) and all(set(r) == {1, 5} for r in res.results.values())
    assert res.families == {"gaussian_noise": "common", "robot:low-light": "robot"}
    assert res.clean.miou == pytest.approx(evaluate(model, data, batch_size=2).miou)
    # Each cell is the evaluation of the corrupted images, whatever the batch size.
    corrupt = CORRUPTIONS.create("gaussian_noise")
    images = torch.stack([data[i][0] for i in range(len(data))])
    noisy = corrupt(images, 5, seed=0, sample_ids=list(range(len(data))))
    one = evaluate(
        model, data, attack=CorruptedImages(corrupt, 5, 0), batch_size=1, keep_inputs=True
    )
    assert one.inputs is not None and torch.equal(one.inputs, noisy)  # scored on these
    assert res.miou("gaussian_noise", 5) == pytest.approx(one.miou)
    assert res.miou("gaussian_noise", 5) != res.clean.miou
    assert res.results["gaussian_noise"][5].attack == {
        "name": "gaussian_noise", "family": "common", "severity": 5, "seed": 0,
    }  # fmt: skip
    assert res.mean_corruption_miou == pytest.approx(
        (res.miou("gaussian_noise", 1) + res.miou("gaussian_noise", 5)) / 2
    )
    assert res.mean_miou("robot") == pytest.approx(
        (res.miou("robot:low-light", 1) + res.miou("robot:low-light", 5)) / 2
    )
    assert not res.complete
    summary = res.to_dict()
    assert summary["miou"]["gaussian_noise"]["5"] == res.miou("gaussian_noise", 5)
    assert math.isnan(res.mean_miou("other"))
    with pytest.raises(ConfigError, match="'fog' at 1"):
        res.miou("fog", 1)


def test_bad_arguments(data: Any, model: Any) -> None:
    with pytest.raises(UnknownNameError, match="Did you mean 'contrast'"):
        evaluate_corruptions(model, data, ["contrst"], [1])
    with pytest.raises(ConfigError, match=r"`severity`.*but got 7"):
        evaluate_corruptions(model, data, ["contrast"], [7])
    with pytest.raises(ConfigError, match="`names`"):
        evaluate_corruptions(model, data, "contrast", [1])
    with pytest.raises(ConfigError, match="`severities`"):
        evaluate_corruptions(model, data, ["contrast"], [])


class Invert:
    """A plugin's corruption: only the call shape, no base class, family or describe."""

    def __call__(self, images: Any, severity: int, *, seed: int = 0, sample_ids: Any = None) -> Any:
        return 1 - images


def test_a_plugin_corruption_without_the_base_class(data: Any, model: Any) -> None:
    with CORRUPTIONS.scope():
        CORRUPTIONS.register("test:invert", obj=Invert)
        res = evaluate_corruptions(model, data, ["test:invert"], [2], device="cpu")
    assert res.families == {"test:invert": "other"}
    assert res.results["test:invert"][2].attack == {"name": "test:invert", "severity": 2, "seed": 0}
    assert math.isnan(res.mean_corruption_miou)
    assert res.mean_miou("other") == res.miou("test:invert", 2)
