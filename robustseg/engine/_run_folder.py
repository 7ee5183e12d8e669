"""The files of a training run folder: their names, writing an epoch, reading it to resume.

A completed epoch is written in this order: ``best.safetensors`` (when the epoch is the new
best), the training state (the previous one kept as ``previous.state.safetensors``),
``last.safetensors``, ``metrics.jsonl``. A kill between any two writes leaves a folder that
resumes from the last epoch whose ``last.safetensors`` was written (:func:`read_state` takes
the previous state when the newer one is of an epoch ``last.safetensors`` does not name).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from robustseg._atomic import atomic_write_text, json_text, make_dirs
from robustseg.engine._fingerprint import mismatch
from robustseg.engine._optimization import Optimization
from robustseg.errors import CheckpointError
from robustseg.models.checkpoint import load_state, read_metadata, save_model
from robustseg.models.safetensors_file import read_safetensors, write_safetensors

# The file names (re-exported by robustseg.engine.train_api, which documents them).
LAST = "last.safetensors"
STATE = "last.state.safetensors"
PREVIOUS_STATE = "previous.state.safetensors"
BEST = "best.safetensors"
METRICS = "metrics.jsonl"


def write_metrics(folder: Path, history: Sequence[Mapping[str, Any]]) -> None:
    """Write ``metrics.jsonl`` (one JSON line per completed epoch), creating the folder."""
    make_dirs(folder)
    atomic_write_text(folder / METRICS, "".join(json_text(r) + "\n" for r in history))


def write_epoch(
    folder: Path,
    model: nn.Module,
    optimization: Optimization,
    meta: Mapping[str, Any],
    *,
    best: bool,
) -> None:
    """Write the checkpoints of a completed epoch, in the order that survives a kill.

    Args:
        folder: the run folder.
        model: the model after the epoch.
        optimization: its optimizer, scaler and schedule.
        meta: the checkpoint metadata (``config_hash``, ``epoch``, ``history``, ...).
        best: whether the epoch is the new best (then ``best.safetensors`` is written too).
    """
    if best:
        save_model(model, folder / BEST, metadata={**meta, "kind": "best"})
    state = optimization.state_dict()
    tensors, structure = _encode_optimizer(state["optimizer"])
    # Keep the previous epoch's state until LAST names the new epoch: a kill between the
    # two writes must leave a resumable pair (see read_state).
    if (folder / STATE).exists():
        os.replace(folder / STATE, folder / PREVIOUS_STATE)
    write_safetensors(
        folder / STATE,
        tensors,
        {
            "config_hash": meta["config_hash"],
            "epoch": meta["epoch"],
            "optimizer": structure,
            "scaler": state["scaler"],
            "scheduler": state["scheduler"],
        },
    )
    save_model(model, folder / LAST, metadata={**meta, "kind": "last"})
    write_metrics(folder, meta["history"])


def resume(
    folder: Path,
    model: nn.Module,
    optimization: Optimization,
    fingerprint: Mapping[str, Any],
    run_hash: str,
) -> dict[str, Any] | None:
    """Load the last completed epoch of the run in ``folder`` into the model and optimisation.

    Args:
        folder: the run folder.
        model: the model to load the weights of ``last.safetensors`` into.
        optimization: the optimizer, scaler and schedule to restore.
        fingerprint: what identifies the run asked for.
        run_hash: its hash.

    Returns:
        The metadata of ``last.safetensors``, or ``None`` when the folder holds no run.

    Raises:
        CheckpointError: the folder holds a run with another configuration, or a corrupt one.
    """
    last = folder / LAST
    if not last.exists():
        return None
    meta = read_metadata(last)
    if meta.get("config_hash") != run_hash:
        raise CheckpointError(
            f"Output folder '{folder}' holds a run with another configuration "
            f"(hash {meta.get('config_hash')} vs {run_hash}): "
            f"{mismatch(meta, fingerprint) or 'unknown differences'}",
            hint="use another output folder, or delete this one to start over",
        )
    state_path, tensors, state = read_state(folder, meta.get("epoch"))
    load_state(model, last)
    try:
        optimization.load_state_dict(
            {
                "optimizer": _decode_optimizer(tensors, state["optimizer"]),
                "scaler": state.get("scaler"),
                "scheduler": state["scheduler"],
            }
        )
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(
            f"Training state '{state_path}' is corrupt: {type(exc).__name__}: {exc}",
            hint="delete the output folder to start over",
        ) from None
    return meta


def read_state(folder: Path, epoch: Any) -> tuple[Path, dict[str, torch.Tensor], Any]:
    """The training state of ``epoch``: ``STATE``, or ``PREVIOUS_STATE`` after a kill between
    writing the new state and the new ``LAST``.

    Args:
        folder: the run folder.
        epoch: the epoch ``last.safetensors`` names.

    Returns:
        ``(path, tensors, metadata)`` of the state file.

    Raises:
        CheckpointError: no state of that epoch, or a corrupt one.
    """
    found = []
    for path in (folder / STATE, folder / PREVIOUS_STATE):
        if not path.exists():
            continue
        tensors, state = read_safetensors(path)
        if state and state.get("epoch") == epoch:
            return path, tensors, state
        found.append(f"'{path}' is of epoch {None if not state else state.get('epoch')}")
    raise CheckpointError(
        f"No training state of epoch {epoch} (the epoch of '{folder / LAST}') in '{folder}': "
        + ("; ".join(found) or f"'{folder / STATE}' does not exist"),
        hint="delete the output folder to start over",
    )


def _encode_optimizer(state: Mapping[str, Any]) -> tuple[dict[str, torch.Tensor], Any]:
    """An optimizer ``state_dict`` as tensors (for safetensors) plus a JSON structure."""
    tensors: dict[str, torch.Tensor] = {}
    encoded: dict[str, Any] = {}
    for index, entry in state["state"].items():
        item: dict[str, Any] = {}
        for key, value in entry.items():
            if isinstance(value, torch.Tensor):
                name = f"optimizer.{index}.{key}"
                tensors[name] = value
                item[key] = {"__tensor__": name}
            else:
                item[key] = value
        encoded[str(index)] = item
    return tensors, {"state": encoded, "param_groups": state["param_groups"]}


def _decode_optimizer(tensors: Mapping[str, torch.Tensor], structure: Any) -> dict[str, Any]:
    """The optimizer ``state_dict`` that :func:`_encode_optimizer` wrote."""
    state: dict[int, dict[str, Any]] = {}
    for index, entry in structure["state"].items():
        item: dict[str, Any] = {}
        for key, value in entry.items():
            if isinstance(value, dict) and "__tensor__" in value:
                item[key] = tensors[value["__tensor__"]]
            else:
                item[key] = value
        state[int(index)] = item
    return {"state": state, "param_groups": structure["param_groups"]}
