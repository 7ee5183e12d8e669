"""Training and evaluation loops (single process and torch.distributed).

Model building and checkpoints live in :mod:`robustseg.models` (``build``, ``checkpoint``);
they are re-exported here, the stable import path.

Example:
    >>> from robustseg import DATASETS, DEFENSES
    >>> from robustseg.engine import TrainConfig, build_model, evaluate, train
    >>> data = DATASETS.create("synthetic-indoor", split="train", image_size=32, num_items=4)
    >>> model = build_model("segformer", variant="tiny", num_classes=data.num_classes, seed=0)
    >>> config = TrainConfig(epochs=1, batch_size=2)
    >>> result = train(model, DEFENSES.create("none"), data, config=config)
    >>> result.epochs_completed
    1
    >>> 0.0 <= evaluate(model, data, batch_size=2).miou <= 1.0
    True
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from robustseg.engine.config import TrainConfig
    from robustseg.engine.device import resolve_device
    from robustseg.engine.eval_result import EvalResult
    from robustseg.engine.evaluation import evaluate
    from robustseg.engine.train_api import prepare_as_is, train
    from robustseg.engine.train_result import TrainResult
    from robustseg.models.build import build_model, model_spec
    from robustseg.models.checkpoint import load_model, load_state, read_metadata, save_model

# Where each public name lives. Imported at first access, so that importing a light
# submodule (``robustseg.engine.config``: the CLI reads it for ``--help``) loads no torch.
_HOMES = {
    "EvalResult": "robustseg.engine.eval_result",
    "TrainConfig": "robustseg.engine.config",
    "TrainResult": "robustseg.engine.train_result",
    "build_model": "robustseg.models.build",
    "evaluate": "robustseg.engine.evaluation",
    "load_model": "robustseg.models.checkpoint",
    "load_state": "robustseg.models.checkpoint",
    "model_spec": "robustseg.models.build",
    "prepare_as_is": "robustseg.engine.train_api",
    "read_metadata": "robustseg.models.checkpoint",
    "resolve_device": "robustseg.engine.device",
    "save_model": "robustseg.models.checkpoint",
    "train": "robustseg.engine.train_api",
}

__all__ = [
    "EvalResult",
    "TrainConfig",
    "TrainResult",
    "build_model",
    "evaluate",
    "load_model",
    "load_state",
    "model_spec",
    "prepare_as_is",
    "read_metadata",
    "resolve_device",
    "save_model",
    "train",
]


def __getattr__(name: str) -> Any:
    if name in _HOMES:
        value = getattr(importlib.import_module(_HOMES[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'robustseg.engine' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_HOMES])
