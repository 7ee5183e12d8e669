"""A robustseg checkpoint (or a training run's folder) as a model entry: ``checkpoint``."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from robustseg.errors import CheckpointError, ConfigError
from robustseg.models.base import SegModel
from robustseg.registry import MODELS, keeps_created_spec

__all__ = ["checkpoint_file", "from_checkpoint", "tiny_files"]

_IN_RUN = ("best.safetensors", "last.safetensors")


def checkpoint_file(path: str | os.PathLike[str]) -> Path:
    """The checkpoint file ``path`` names: itself, ``path.safetensors``, or a run folder's best.

    A run folder (``robustseg train --out DIR``) gives ``DIR/best.safetensors``, else
    ``DIR/last.safetensors``; ``DIR/best`` and a ``.json`` sidecar name their
    ``.safetensors``.

    Raises:
        CheckpointError: nothing there, or a folder without a checkpoint (its files listed).
    """
    given = Path(path).expanduser()
    if given.is_dir():
        for name in _IN_RUN:
            if (given / name).is_file():
                return given / name
        present = sorted(p.name for p in given.iterdir())[:10]
        raise CheckpointError(
            f"Expected the folder `path`='{path}' to hold {' or '.join(_IN_RUN)} (a training "
            f"run), but it has {present}"
        )
    if given.suffix == ".json":
        given = given.with_suffix(".safetensors")
    if not given.is_file() and given.with_suffix(".safetensors").is_file():
        given = given.with_suffix(".safetensors")
    if not given.is_file():
        raise CheckpointError(f"Expected `path`='{path}' to be a checkpoint, but it does not exist")
    return given


@MODELS.register(
    "checkpoint",
    description="A robustseg checkpoint file or training run folder (best, else last).",
)
@keeps_created_spec
def from_checkpoint(path: str, num_classes: int | None = None) -> SegModel:
    """The model of a robustseg checkpoint, rebuilt from what it records, in train mode.

    Args:
        path: a ``.safetensors`` checkpoint, its ``.json`` sidecar, ``DIR/best``, or a run
            folder (see :func:`checkpoint_file`).
        num_classes: when given, checked against the checkpoint's.

    Returns:
        The model with the checkpoint's weights.

    Raises:
        CheckpointError: see :func:`checkpoint_file` and
            :func:`robustseg.models.checkpoint.load_model`.
        ConfigError: a checkpoint of another number of classes.
    """
    from robustseg.models.checkpoint import load_model

    if not isinstance(path, (str, os.PathLike)) or not str(path):
        raise ConfigError(f"Expected argument `path` to be a checkpoint path, but got {path!r}")
    model, _ = load_model(checkpoint_file(path))
    got = getattr(model, "num_classes", None)
    if num_classes is not None and got != num_classes:
        raise ConfigError(
            f"Expected the checkpoint `path`='{path}' to have `num_classes`={num_classes}, but "
            f"its model has {got}"
        )
    if not isinstance(model, SegModel):
        raise CheckpointError(f"Checkpoint '{path}' holds a {type(model).__name__}, not a SegModel")
    return model.train()


def tiny_files(folder: Path, num_classes: int) -> dict[str, Any]:
    """Write a tiny checkpoint into ``folder``; the entry's test arguments for it."""
    from robustseg.models.build import build_model
    from robustseg.models.checkpoint import save_model

    model = build_model("segformer", variant="tiny", num_classes=num_classes, seed=0)
    path = save_model(model, Path(folder) / f"tiny_checkpoint_{num_classes}.safetensors")
    return {"path": str(path)}


from_checkpoint.tiny_files = tiny_files  # type: ignore[attr-defined]
