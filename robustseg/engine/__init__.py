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

from robustseg.engine.config import TrainConfig
from robustseg.engine.distributed import resolve_device
from robustseg.engine.evaluation import EvalResult, evaluate
from robustseg.engine.training import TrainResult, prepare_as_is, train
from robustseg.models.build import build_model, model_spec
from robustseg.models.checkpoint import load_model, load_state, read_metadata, save_model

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
