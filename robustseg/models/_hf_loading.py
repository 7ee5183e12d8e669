"""Loading transformers models and their preprocessor configs from a directory or hub id."""

from __future__ import annotations

import json
import os
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torch import nn

from robustseg.errors import CheckpointError

__all__ = ["load_pretrained", "read_preprocessor"]

#: Files of which a ``save_pretrained`` directory holds at least one.
WEIGHT_FILES = (
    "model.safetensors",
    "model.safetensors.index.json",
    "pytorch_model.bin",
    "pytorch_model.bin.index.json",
)


def _is_pathlike(text: str) -> bool:
    """Whether ``text`` can only be meant as a filesystem path (not a hub id)."""
    if os.path.isabs(text) or text.startswith(("~", ".")) or "\\" in text:
        return True
    parts = text.split("/")
    return len(parts) > 2 or any(not part for part in parts)


def _unpickler_reason(exc: Exception) -> str:
    """The line of torch's weights-only error that says what was refused."""
    for line in str(exc).splitlines():
        if "WeightsUnpickler error:" in line:
            return line.split("WeightsUnpickler error:", 1)[1].strip()
    return type(exc).__name__


def _check_directory(local: Path, pretrained: str, what: str) -> None:
    if not (local / "config.json").is_file():
        raise CheckpointError(
            f"Expected the {what} checkpoint directory `pretrained`='{pretrained}' to "
            "contain config.json, but it does not",
            hint="save checkpoints with model.save_pretrained(directory)",
        )
    if not any((local / name).is_file() for name in WEIGHT_FILES):
        present = sorted(p.name for p in local.iterdir())[:10]
        raise CheckpointError(
            f"The {what} directory '{pretrained}' holds no weights: expected one of "
            f"{', '.join(WEIGHT_FILES)}, but it has {present}",
            hint="copy the weights file written by save_pretrained next to config.json",
        )


def _source(pretrained: str, what: str) -> tuple[str, bool]:
    local = Path(pretrained).expanduser()
    if local.is_dir():
        _check_directory(local, pretrained, what)
        return str(local), True
    if local.exists():
        raise CheckpointError(
            f"Expected argument `pretrained` to be a checkpoint directory, but '{pretrained}' "
            "is a file",
            hint="pass the directory that holds config.json and the weights",
        )
    if _is_pathlike(pretrained):
        raise CheckpointError(
            f"Expected argument `pretrained` to be a checkpoint directory or a Hugging Face hub "
            f"id, but the directory '{pretrained}' does not exist"
        )
    return pretrained, False


def load_pretrained(
    pretrained: str,
    *,
    num_classes: int | None,
    overrides: Mapping[str, Any] | None = None,
    auto: bool = False,
) -> nn.Module:
    """A transformers segmentation network from a directory or hub id, loaded safely.

    Args:
        pretrained: a ``save_pretrained`` directory or a hub id.
        num_classes: the head's classes (a head of another size is replaced by a freshly
            initialised one); ``None`` keeps the checkpoint's head.
        overrides: config fields passed to ``from_pretrained``.
        auto: load with ``AutoModelForSemanticSegmentation`` (any architecture) rather than
            ``SegformerForSemanticSegmentation``.

    Returns:
        The network, in float32.

    Raises:
        CheckpointError: a missing directory, one without config or weights, a pickle weights
            file that needs code to load, or a hub id that cannot be loaded (e.g. offline).
    """
    from transformers import AutoModelForSemanticSegmentation, SegformerForSemanticSegmentation

    what = "transformers" if auto else "SegFormer"
    source, is_dir = _source(pretrained, what)
    cls: Any = AutoModelForSemanticSegmentation if auto else SegformerForSemanticSegmentation
    head = {} if num_classes is None else {"num_labels": num_classes}
    try:
        net = cls.from_pretrained(
            source, ignore_mismatched_sizes=True, **head, **dict(overrides or {})
        )
    except pickle.UnpicklingError as exc:
        # torch.load(weights_only=True) refused a pickle that needs arbitrary code to load.
        raise CheckpointError(
            f"Refusing to load {what} weights from `pretrained`='{pretrained}': a pickle "
            "weights file (.bin) there needs code execution to load "
            f"({_unpickler_reason(exc)})",
            hint="only load checkpoints you trust; prefer model.safetensors "
            "(save_pretrained writes it)",
        ) from None
    except (OSError, ValueError, KeyError, RuntimeError) as exc:
        where = "directory" if is_dir else "hub id"
        offline = os.environ.get("HF_HUB_OFFLINE", "").strip().lower() not in ("", "0", "false")
        hint = (
            "hub ids need network access (HF_HUB_OFFLINE is set); pass a local directory "
            "saved with save_pretrained instead"
            if offline and where == "hub id"
            else "pass a directory saved with save_pretrained, or a hub id such as 'nvidia/mit-b0'"
        )
        raise CheckpointError(
            f"Could not load {what} weights from {where} `pretrained`='{pretrained}': "
            f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}",
            hint=hint,
        ) from exc
    return net.float()


def read_preprocessor(pretrained: str) -> dict[str, Any] | None:
    """The ``preprocessor_config.json`` of a directory or (cached) hub id, or ``None``.

    Raises:
        CheckpointError: the file exists but is not a JSON object.
    """
    local = Path(pretrained).expanduser()
    if local.is_dir():
        path: Path | None = local / "preprocessor_config.json"
    else:
        try:
            from transformers.utils import cached_file

            found = cached_file(
                pretrained,
                "preprocessor_config.json",
                _raise_exceptions_for_missing_entries=False,
                _raise_exceptions_for_connection_errors=False,
            )
        except (OSError, ValueError):
            found = None
        path = Path(found) if found else None
    if path is None or not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"Cannot read the preprocessor config '{path}': {exc}") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"Expected '{path}' to hold a JSON object, but got {type(data)}")
    return data
