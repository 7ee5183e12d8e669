"""The data a checkpoint is evaluated on (datasets.checkpoint_data), as eval and attack use it."""

from __future__ import annotations

from pathlib import Path

import pytest

from robustseg.datasets.checkpoint_data import (
    TRAINING_DATA_KEY,
    checkpoint_data,
    training_data_metadata,
)
from robustseg.engine import build_model, read_metadata, save_model
from robustseg.errors import ConfigError, UnknownNameError

RECORDED = {"image_size": 24, "num_items": 3, "augment": True}


def test_recorded_dataset_is_rebuilt_for_another_split(tmp_path: Path) -> None:
    # Through a real checkpoint's metadata, the way `robustseg train` records it.
    net = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    meta = training_data_metadata("synthetic-indoor", RECORDED, val_split="val")
    path = save_model(net, tmp_path / "m.safetensors", metadata=meta)
    recorded = read_metadata(path)
    assert recorded[TRAINING_DATA_KEY]["dataset_kwargs"] == RECORDED

    data = checkpoint_data(recorded, split="test")
    assert data.name == "synthetic-indoor" and data.split == "test"
    assert data.kwargs == {"image_size": 24, "num_items": 3}  # augmentation off
    assert len(data.dataset) == 3 and data.dataset[0][0].shape == (3, 24, 24)
    assert data.describe() == {"name": "synthetic-indoor", "split": "test", "kwargs": data.kwargs}
    data.check_model(net)


def test_overrides_win_and_another_dataset_drops_the_recorded_arguments() -> None:
    meta = training_data_metadata("synthetic-indoor", RECORDED)
    data = checkpoint_data(meta, split="test", overrides={"image_size": [16, 20]})
    assert data.kwargs == {"image_size": [16, 20], "num_items": 3}
    assert data.dataset[0][0].shape == (3, 16, 20)
    # Another dataset than the recorded one: none of the recorded arguments apply.
    with pytest.raises(UnknownNameError, match="nope"):
        checkpoint_data(meta, split="test", dataset="nope")


def test_fresh_model_takes_the_default_else_refuses() -> None:
    data = checkpoint_data({}, split="test", default="synthetic-indoor", overrides={"num_items": 2})
    assert data.name == "synthetic-indoor" and data.kwargs == {"num_items": 2}
    with pytest.raises(ConfigError, match="Checkpoint 'x' does not say which dataset"):
        checkpoint_data({"model": {}}, split="test", source="Checkpoint 'x'")
    # The hint names the caller's own option (benchmarks/attacks.py: --stop-data).
    with pytest.raises(ConfigError) as refused:
        checkpoint_data({}, split="test", dataset_option="--stop-data")
    assert "--stop-data on the command line" in str(refused.value.hint)


def test_empty_split_and_wrong_class_count_are_refused() -> None:
    meta = training_data_metadata("synthetic-indoor", {"num_items": 2, "image_size": 16})
    data = checkpoint_data(meta, split="test")
    wrong = build_model("segformer", variant="tiny", num_classes=5, seed=0)
    with pytest.raises(
        ConfigError, match="predicts 5 classes, but dataset 'synthetic-indoor' has 2"
    ):
        data.check_model(wrong)
    with pytest.raises(ConfigError, match="num_items"):
        checkpoint_data(meta, split="test", overrides={"num_items": 0})
