"""What identifies a training run: the fingerprint a resumed run must match, and its hash."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from robustseg._atomic import json_ready
from robustseg._provenance import stable_hash
from robustseg.engine.config import TrainConfig
from robustseg.models.checkpoint import model_metadata

__all__ = [
    "TRAINING_FORMAT",
    "describe_dataset",
    "fingerprint",
    "initial_weights",
    "mismatch",
    "run_hash",
    "weights_digest",
]

#: What a saved training state means (seeding, schedule, state layout). Changed whenever a
#: resumed run would continue differently than the run that wrote it, so that such a folder
#: is refused instead of being continued into a mixture. 2: seeds from
#: :func:`robustseg.seeding.derive_seed`, the schedule's state in the training state.
TRAINING_FORMAT = 2


def describe_dataset(dataset: Any) -> dict[str, Any] | None:
    """``dataset.describe()`` when it has one, else its class and length (``None``: no set)."""
    if dataset is None:
        return None
    describe = getattr(dataset, "describe", None)
    if callable(describe):
        return dict(describe())
    return {"class": type(dataset).__name__, "num_items": len(dataset)}


def weights_digest(model: nn.Module) -> str:
    """The SHA-256 of ``model``'s ``state_dict``: every name, dtype, shape and byte.

    Equal for equal weights on any device; one changed bit of any tensor changes it.
    """
    digest = hashlib.sha256()
    for name, tensor in model.state_dict().items():
        flat = tensor.detach().to("cpu").contiguous().reshape(-1)
        digest.update(f"{name}|{tensor.dtype}|{list(tensor.shape)}|".encode())
        digest.update(flat.view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def initial_weights(model: nn.Module) -> dict[str, Any]:
    """Where a run starts from: the model entry that made the weights and their digest.

    Returns:
        ``{"model": {"name", "kwargs"}, "weights_sha256": ...}``: the registry entry and
        its arguments (a ``pretrained`` directory or hub id, a weights file, ... as given)
        and :func:`weights_digest` of the weights the first step starts from.
    """
    meta = model_metadata(model)
    return {
        "model": {"name": meta.get("name"), "kwargs": meta.get("kwargs")},
        "weights_sha256": weights_digest(model),
    }


def fingerprint(
    model: nn.Module, defense: Any, train_set: Any, val_set: Any, config: TrainConfig
) -> dict[str, Any]:
    """Everything that determines a run's result (not the device, workers or logging).

    Args:
        model: the model (its spec; the parameter shapes of a model without one).
        defense: the defense (its ``describe()``, with its training attack).
        train_set: the training split.
        val_set: the validation split or ``None``.
        config: the train config (its ``hashed()`` fields).

    Returns:
        A JSON-serialisable mapping; checkpoints record it next to its :func:`run_hash`.
        ``init`` is :func:`initial_weights`, so a run folder resumes only from the weights
        it started from.
    """
    meta = model_metadata(model)
    if meta.get("name") is None:
        # Not built through MODELS: identify it by its parameter shapes instead.
        meta["parameter_shapes"] = [list(p.shape) for p in model.state_dict().values()]
    return {
        "training_format": TRAINING_FORMAT,
        "model": meta,
        "defense": defense.describe(),
        "dataset": describe_dataset(train_set),
        "val_dataset": describe_dataset(val_set),
        "train_config": config.hashed(),
        "init": initial_weights(model),
    }


def run_hash(value: Mapping[str, Any]) -> str:
    """The hash of a :func:`fingerprint` as checkpoints record it (the library's one hash).

    Hashed in the form the checkpoint's JSON holds (:func:`robustseg._atomic.json_ready`),
    so the hash is that of what the checkpoint records.

    Raises:
        TypeError: ``value`` holds a value that is not JSON, naming where it sits.
    """
    return stable_hash(value)


def mismatch(recorded: Mapping[str, Any], expected: Mapping[str, Any], *, limit: int = 5) -> str:
    """The entries in which a checkpoint's metadata differs from a fingerprint, for people.

    Args:
        recorded: the metadata of a checkpoint (a superset of a fingerprint's entries; its
            ``train_config`` holds every field).
        expected: the fingerprint of the run asked for.
        limit: how many differences to name.

    Returns:
        ``"train_config.lr: 0.05 -> 0.02; ..."`` (``""`` when nothing differs).
    """
    # Compare what is written with what was written (tuples become lists, NaN null, ...).
    new = json_ready(expected)
    old = {key: recorded.get(key) for key in new}
    stored = old.get("train_config")
    if isinstance(stored, Mapping):
        old["train_config"] = {k: v for k, v in stored.items() if k in new["train_config"]}
    diffs = _differences(old, new)
    more = f"; and {len(diffs) - limit} more" if len(diffs) > limit else ""
    return "; ".join(diffs[:limit]) + more


def _differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        out: list[str] = []
        for key in sorted(set(old) | set(new), key=str):
            where = f"{prefix}.{key}" if prefix else str(key)
            out.extend(_differences(old.get(key), new.get(key), where))
        return out
    return [] if old == new else [f"{prefix}: {old!r} -> {new!r}"]
