"""TrainConfig: strict fields, one ConfigError per bad call, replace and hashing."""

from __future__ import annotations

import dataclasses
import pickle

import pytest

from robustseg.engine import TrainConfig
from robustseg.errors import ConfigError


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"epochs": 0}, "Expected argument `epochs` to be an int >= 1, but got 0"),
        ({"epochs": "3"}, "Expected argument `epochs` to be an int, but got '3'"),
        ({"epochs": 2.0}, "Expected argument `epochs` to be an int, but got 2.0"),
        ({"batch_size": True}, "Expected argument `batch_size` to be an int, but got True"),
        ({"lr": -1.0}, "Expected argument `lr` to be a finite float > 0, but got -1.0"),
        ({"lr": "0.1"}, "Expected argument `lr` to be a float > 0, but got '0.1'"),
        ({"momentum": float("nan")}, "`momentum` to be a finite float >= 0, but got nan"),
        ({"weight_decay": -1e-4}, "`weight_decay` to be a finite float >= 0"),
        ({"patience": 0}, "Expected argument `patience` to be an int >= 1, but got 0"),
        ({"seed": -1}, "Expected argument `seed` to be an int >= 0, but got -1"),
        ({"steps_per_epoch": 0}, "`steps_per_epoch` to be an int >= 1"),
        ({"device": 3}, "Expected argument `device` to be a string, but got 3"),
        ({"device": ""}, "Expected argument `device` to be a non-empty string"),
        ({"amp": "nope"}, "Expected argument `amp` to be a bool (true/false, 1/0, yes/no)"),
        ({"progress": 2}, "Expected argument `progress` to be a bool"),
        ({"batchsize": 4}, "Unknown TrainConfig argument `batchsize`. Did you mean `batch_size`?"),
        ({"optimizer": "adam"}, "Unknown optimizer 'adam'. Did you mean 'adamw'?"),
        ({"optimizer": "rmsprop"}, "Unknown optimizer 'rmsprop'"),
        ({"schedule": "cos"}, "Unknown schedule 'cos'. Did you mean 'cosine'?"),
        ({"freeze": 3}, "Expected argument `freeze` to be a list of layer names, but got 3"),
        ({"freeze": ["a", ""]}, "Expected argument `freeze[]` to be a non-empty string"),
        ({"freeze": ["a", "a"]}, "Expected argument `freeze` without repeated names"),
    ],
)
def test_bad_values_are_one_config_error(changes: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError) as info:
        TrainConfig(**changes)  # type: ignore[arg-type]
    assert message in info.value.message


def test_several_bad_values_are_reported_together() -> None:
    with pytest.raises(ConfigError) as info:
        TrainConfig(epochs=0, lr=0.0)
    assert "`epochs`" in info.value.message and "`lr`" in info.value.message


@pytest.mark.parametrize(("text", "value"), [("false", False), ("No", False), ("yes", True)])
def test_booleans_from_text_are_parsed_strictly(text: str, value: bool) -> None:
    config = TrainConfig(amp=text, channels_last=text)  # type: ignore[arg-type]
    assert config.amp is value and config.channels_last is value


def test_none_where_allowed() -> None:
    config = TrainConfig(patience=None, steps_per_epoch=None)
    assert config.patience is None and config.steps_per_epoch is None


def test_replace_checks_and_both_spellings_agree() -> None:
    config = TrainConfig(epochs=3)
    assert config.replace(progress=False) == dataclasses.replace(config, progress=False)
    assert config.replace(progress=False).epochs == 3
    with pytest.raises(ConfigError, match="`batch_size`"):
        config.replace(batch_size=0)
    with pytest.raises(ConfigError, match="`batch_size`"):
        dataclasses.replace(config, batch_size=0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.epochs = 4  # type: ignore[misc]


def test_to_dict_hashed_and_pickle() -> None:
    config = TrainConfig(epochs=2, device="cpu", num_workers=2)
    assert list(config.to_dict()) == [f.name for f in dataclasses.fields(TrainConfig)]
    assert TrainConfig(**config.to_dict()) == config
    hashed = config.hashed()
    assert {"device", "num_workers", "log_every", "progress"}.isdisjoint(hashed)
    assert hashed == TrainConfig(epochs=2, device="cuda", progress=False).hashed()
    assert pickle.loads(pickle.dumps(config)) == config


def test_freeze_from_a_list_or_one_name() -> None:
    assert TrainConfig(freeze=["encoder.stage1", "encoder.stage2"]).freeze == (
        "encoder.stage1",
        "encoder.stage2",
    )
    assert TrainConfig(freeze="decoder").freeze == ("decoder",)  # type: ignore[arg-type]
    config = TrainConfig(freeze=["decoder"], optimizer="adamw", schedule="cosine")
    assert TrainConfig(**config.to_dict()) == config
    assert {"freeze", "optimizer", "schedule"} <= set(config.hashed())
    assert config.hashed() != TrainConfig().hashed()
