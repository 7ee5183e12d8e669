"""Training speed options: amp reaches the training attack, channels-last, torch.compile."""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import nn

from robustseg import DATASETS, DEFENSES
from robustseg.engine import TrainConfig, train
from robustseg.errors import ConfigError
from robustseg.models import wrap_module
from robustseg.models._tinynet import TinyConvNet
from robustseg.models.safetensors_file import read_safetensors

ATTACK = {"name": "pgd", "eps": 0.02, "steps": 2, "seed": 0}


def _data() -> Any:
    return DATASETS.create("synthetic-indoor", split="train", image_size=32, num_items=4, seed=0)


def _config(**changes: Any) -> TrainConfig:
    base = {"epochs": 1, "batch_size": 2, "lr": 0.05, "seed": 0, "progress": False}
    return TrainConfig(**{**base, **changes})


def _record_dtypes(model: nn.Module) -> list[tuple[torch.dtype, bool]]:
    """(output dtype, whether the weights were trainable) of every first-conv forward."""
    conv = next(m for m in model.modules() if isinstance(m, nn.Conv2d))
    seen: list[tuple[torch.dtype, bool]] = []

    def hook(module: nn.Module, _inputs: Any, out: torch.Tensor) -> None:
        seen.append((out.dtype, any(p.requires_grad for p in module.parameters())))

    conv.register_forward_hook(hook)
    return seen


@pytest.mark.parametrize("amp", [False, True])
def test_the_training_attack_inherits_amp(amp: bool) -> None:
    torch.manual_seed(0)
    model = wrap_module(TinyConvNet(2), num_classes=2, layer_aliases=TinyConvNet.ALIASES)
    seen = _record_dtypes(model)
    result = train(
        model,
        DEFENSES.create("at", attack=ATTACK),
        _data(),
        config=_config(amp=amp, channels_last=True, steps_per_epoch=1),
    )
    assert math.isfinite(result.history[0]["train"]["total"])
    attack_passes = [dtype for dtype, trainable in seen if not trainable]
    training_passes = [dtype for dtype, trainable in seen if trainable]
    assert len(attack_passes) >= ATTACK["steps"] and training_passes
    expected = torch.bfloat16 if amp else torch.float32
    assert set(attack_passes) == set(training_passes) == {expected}


def test_compile_is_a_strict_flag_outside_the_result_hash() -> None:
    assert TrainConfig(compile="yes").compile is True
    assert TrainConfig().compile is False
    assert "compile" in TrainConfig(compile=True).to_dict()
    assert TrainConfig(compile=True).hashed() == TrainConfig().hashed()
    assert TrainConfig(channels_last=True).hashed() != TrainConfig().hashed()
    with pytest.raises(ConfigError, match="compile"):
        TrainConfig(compile="maybe")


def test_compile_reaches_the_trainer_and_checkpoints_keep_their_keys(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Dynamo disabled: torch.compile wraps the model but runs it eagerly, so the wiring
    # is checked in seconds; the real compilation is the opt-in test below.
    monkeypatch.setattr(torch._dynamo.config, "disable", True)
    _check_compiled_training(tmp_path)


@pytest.mark.slow
@pytest.mark.skipif(
    os.environ.get("ROBUSTSEG_TEST_COMPILE") != "1",
    reason="torch.compile with inductor takes minutes on a shared CPU; "
    "set ROBUSTSEG_TEST_COMPILE=1 to run it",
)
@pytest.mark.skipif(shutil.which("gcc") is None, reason="torch.compile on CPU needs gcc")
def test_compiled_training_saves_plain_checkpoints(tmp_path: Path) -> None:
    _check_compiled_training(tmp_path)


def _check_compiled_training(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = wrap_module(TinyConvNet(2), num_classes=2, layer_aliases=TinyConvNet.ALIASES)
    plain_keys = set(model.state_dict())
    data = _data()
    result = train(
        model,
        DEFENSES.create("none"),
        data,
        config=_config(compile=True, steps_per_epoch=1),
        out_dir=tmp_path,
    )
    assert result.model._compiled_call_impl is not None
    tensors, meta = read_safetensors(tmp_path / "last.safetensors")
    assert meta is not None and meta["train_config"]["compile"] is True
    assert set(tensors) == plain_keys  # no "_orig_mod." prefixes
    x = torch.stack([data[i][0] for i in range(2)])
    result.model.eval()
    with torch.no_grad():
        compiled = result.model(x)
    result.model.load_state_dict(tensors)
    with torch.no_grad():
        torch.testing.assert_close(compiled, result.model.forward(x), rtol=1e-4, atol=1e-5)
