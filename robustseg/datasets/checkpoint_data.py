"""The data a checkpoint is evaluated on: by default the dataset it was trained on.

``robustseg train`` records in each checkpoint's metadata which dataset it trained on and
with which arguments (:func:`training_data_metadata`); ``robustseg eval`` and
``robustseg attack`` rebuild that dataset for another split with :func:`checkpoint_data`
(augmentation off), so a checkpoint trained at 48x64 is evaluated at 48x64 unless told
otherwise.

Example:
    >>> from robustseg.datasets.checkpoint_data import checkpoint_data, training_data_metadata
    >>> metadata = training_data_metadata("synthetic-indoor", {"image_size": 32, "augment": True})
    >>> data = checkpoint_data(metadata, split="test", overrides={"num_items": 2})
    >>> data.name, data.kwargs, len(data.dataset)
    ('synthetic-indoor', {'image_size': 32, 'num_items': 2}, 2)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from torch import nn

from robustseg.datasets.base import SegDataset
from robustseg.errors import ConfigError
from robustseg.registry import DATASETS

__all__ = ["TRAINING_DATA_KEY", "CheckpointData", "checkpoint_data", "training_data_metadata"]

#: The checkpoint metadata key under which a training run records its dataset.
TRAINING_DATA_KEY = "cli"


def training_data_metadata(
    dataset: str,
    kwargs: Mapping[str, Any],
    *,
    train_split: str = "train",
    val_split: str | None = None,
) -> dict[str, Any]:
    """The checkpoint metadata that lets :func:`checkpoint_data` rebuild the training data.

    Args:
        dataset: the DATASETS name trained on.
        kwargs: the dataset's arguments (without ``split``).
        train_split: the training split.
        val_split: the validation split, or ``None``.

    Returns:
        ``{TRAINING_DATA_KEY: {...}}``, to merge into the checkpoint metadata.
    """
    return {
        TRAINING_DATA_KEY: {
            "dataset": dataset,
            "dataset_kwargs": dict(kwargs),
            "train_split": train_split,
            "val_split": val_split,
        }
    }


@dataclass(frozen=True)
class CheckpointData:
    """One split of the dataset a checkpoint is evaluated on.

    Attributes:
        name: the DATASETS name.
        split: the split.
        kwargs: the arguments it was created with (besides ``split``).
        dataset: the dataset.
    """

    name: str
    split: str
    kwargs: dict[str, Any]
    dataset: SegDataset

    def check_model(self, model: nn.Module, *, hint: str | None = None) -> None:
        """Refuse a model that predicts another number of classes than the dataset has.

        Raises:
            ConfigError: naming both numbers.
        """
        wanted = self.dataset.num_classes
        predicted = getattr(model, "num_classes", wanted)
        if predicted != wanted:
            raise ConfigError(
                f"The model predicts {predicted} classes, but dataset '{self.name}' has {wanted}",
                hint=hint or "use a checkpoint trained on this dataset",
            )

    def describe(self) -> dict[str, Any]:
        """``{"name", "split", "kwargs"}``: what to record with results."""
        return {"name": self.name, "split": self.split, "kwargs": dict(self.kwargs)}


def checkpoint_data(
    metadata: Mapping[str, Any] | None,
    *,
    split: str,
    dataset: str | None = None,
    overrides: Mapping[str, Any] | None = None,
    default: str | None = None,
    source: str = "The checkpoint",
    dataset_option: str = "--dataset",
) -> CheckpointData:
    """Build ``split`` of the dataset to evaluate a checkpoint on.

    The dataset is ``dataset`` if given, else the one the checkpoint's metadata records,
    else ``default``. When it is the recorded one, the recorded arguments are reused
    (``augment`` dropped); ``overrides`` win over them.

    Args:
        metadata: the checkpoint's metadata (``None`` or ``{}`` for a fresh model).
        split: the split to build.
        dataset: a DATASETS name that replaces the recorded one.
        overrides: dataset arguments that replace recorded ones (e.g. ``image_size``).
        default: the dataset when neither ``dataset`` nor the metadata names one.
        source: how errors name the checkpoint (e.g. ``"Checkpoint 'run/best.safetensors'"``).
        dataset_option: the caller's option that names a dataset, for the error's hint.

    Returns:
        The :class:`CheckpointData`.

    Raises:
        ConfigError: no dataset named anywhere, or an empty split.
        UnknownNameError: an unknown dataset name.
    """
    trained = dict((metadata or {}).get(TRAINING_DATA_KEY) or {})
    name = dataset or trained.get("dataset") or default
    if not name:
        raise ConfigError(
            f"{source} does not say which dataset it was trained on",
            hint=f"name the dataset ({dataset_option} on the command line)",
        )
    kwargs: dict[str, Any] = {}
    if name == trained.get("dataset"):
        kwargs.update(trained.get("dataset_kwargs") or {})
    kwargs.pop("augment", None)
    kwargs.update(overrides or {})
    data = DATASETS.create(name, split=split, **kwargs)
    if len(data) == 0:
        raise ConfigError(f"Dataset '{name}' split '{split}' is empty")
    return CheckpointData(name=name, split=split, kwargs=kwargs, dataset=data)
