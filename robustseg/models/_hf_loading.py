"""Loading transformers models and their preprocessor configs from a directory or hub id."""

from __future__ import annotations

import json
import os
import pickle
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import nn

from robustseg.errors import CheckpointError

__all__ = ["LoadedNetwork", "load_pretrained", "read_preprocessor"]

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


def _check_directory(local: Path, pretrained: str, what: str, argument: str) -> None:
    if not (local / "config.json").is_file():
        raise CheckpointError(
            f"Expected the {what} checkpoint directory `{argument}`='{pretrained}' to "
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


def _source(pretrained: str, what: str, argument: str) -> tuple[str, bool]:
    local = Path(pretrained).expanduser()
    if local.is_dir():
        _check_directory(local, pretrained, what, argument)
        return str(local), True
    if local.exists():
        raise CheckpointError(
            f"Expected argument `{argument}` to be a checkpoint directory, but '{pretrained}' "
            "is a file",
            hint="pass the directory that holds config.json and the weights",
        )
    if _is_pathlike(pretrained):
        raise CheckpointError(
            f"Expected argument `{argument}` to be a checkpoint directory or a Hugging Face "
            f"hub id, but the directory '{pretrained}' does not exist"
        )
    return pretrained, False


@dataclass(frozen=True)
class LoadedNetwork:
    """A transformers network and what loading it changed.

    Attributes:
        net: the network, in float32.
        replaced_head: the names of the tensors re-initialised because the checkpoint's
            head has another number of classes than asked for (empty when the head is
            the checkpoint's own).
    """

    net: nn.Module
    replaced_head: tuple[str, ...]


def _replaced_head(
    mismatched: Iterable[tuple[str, Any, Any]],
    num_classes: int | None,
    where: str,
) -> tuple[str, ...]:
    """The head tensors of ``mismatched`` (checkpoint shape -> model shape differing only in
    the class dimension, the first, set to ``num_classes``).

    Raises:
        CheckpointError: any other shape mismatch: the config does not fit its weights, and
            transformers would re-initialise those tensors at random.
    """
    head: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = []
    other: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = []
    for key, ckpt, model in sorted(mismatched, key=lambda entry: entry[0]):
        ckpt, model = tuple(ckpt), tuple(model)
        is_head = (
            num_classes is not None
            and len(ckpt) == len(model) >= 1
            and model[0] == num_classes
            and ckpt[1:] == model[1:]
        )
        (head if is_head else other).append((key, ckpt, model))
    if other:
        shown = "; ".join(
            f"{k} {list(c)} in the weights, {list(m)} in the config" for k, c, m in other[:3]
        )
        more = f" and {len(other) - 3} more" if len(other) > 3 else ""
        raise CheckpointError(
            f"The config of {where} does not fit its weights: {len(other)} tensors have other "
            f"shapes ({shown}{more}), so they would be re-initialised at random",
            hint="use the config.json saved with these weights (save_pretrained writes both)",
        )
    return tuple(key for key, _, _ in head)


def _load_error(
    exc: Exception, what: str, argument: str, pretrained: str, is_dir: bool
) -> CheckpointError:
    """The one-line error of a failed ``from_pretrained``."""
    from safetensors import SafetensorError

    if isinstance(exc, pickle.UnpicklingError):
        # torch.load(weights_only=True) refused a pickle that needs arbitrary code to load.
        return CheckpointError(
            f"Refusing to load {what} weights from `{argument}`='{pretrained}': a pickle "
            "weights file (.bin) there needs code execution to load "
            f"({_unpickler_reason(exc)})",
            hint="only load checkpoints you trust; prefer model.safetensors "
            "(save_pretrained writes it)",
        )
    if isinstance(exc, SafetensorError):
        return CheckpointError(
            f"Cannot read the {what} weights of `{argument}`='{pretrained}': the safetensors "
            f"file is damaged or truncated ({exc})",
            hint="save the model again with save_pretrained, or copy the weights file again",
        )
    where = "directory" if is_dir else "hub id"
    offline = os.environ.get("HF_HUB_OFFLINE", "").strip().lower() not in ("", "0", "false")
    hint = (
        "hub ids need network access (HF_HUB_OFFLINE is set); pass a local directory "
        "saved with save_pretrained instead"
        if offline and where == "hub id"
        else "pass a directory saved with save_pretrained, or a hub id such as 'nvidia/mit-b0'"
    )
    return CheckpointError(
        f"Could not load {what} weights from {where} `{argument}`='{pretrained}': "
        f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}",
        hint=hint,
    )


def load_pretrained(
    pretrained: str,
    *,
    num_classes: int | None,
    overrides: Mapping[str, Any] | None = None,
    auto: bool = False,
    argument: str = "pretrained",
) -> LoadedNetwork:
    """A transformers segmentation network from a directory or hub id, loaded safely.

    Args:
        pretrained: a ``save_pretrained`` directory or a hub id.
        num_classes: the head's classes (a head of another size is replaced by a freshly
            initialised one, named in the result's ``replaced_head``); ``None`` keeps the
            checkpoint's head.
        overrides: config fields passed to ``from_pretrained``.
        auto: load with ``AutoModelForSemanticSegmentation`` (any architecture) rather than
            ``SegformerForSemanticSegmentation``.
        argument: the name of the model entry's argument that gave ``pretrained`` (errors
            name it).

    Returns:
        The network (in float32) and the head tensors replaced.

    Raises:
        CheckpointError: a missing directory, one without config or weights, an unreadable
            or truncated weights file, a pickle weights file that needs code to load, a
            config that does not fit its weights (tensors of other shapes outside the
            head), or a hub id that cannot be loaded (e.g. offline).
    """
    from safetensors import SafetensorError
    from transformers import AutoModelForSemanticSegmentation, SegformerForSemanticSegmentation

    what = "transformers" if auto else "SegFormer"
    source, is_dir = _source(pretrained, what, argument)
    cls: Any = AutoModelForSemanticSegmentation if auto else SegformerForSemanticSegmentation
    head = {} if num_classes is None else {"num_labels": num_classes}
    try:
        net, info = cls.from_pretrained(
            source,
            ignore_mismatched_sizes=True,
            output_loading_info=True,
            **head,
            **dict(overrides or {}),
        )
    except (
        pickle.UnpicklingError,
        SafetensorError,
        OSError,
        ValueError,
        KeyError,
        RuntimeError,
    ) as exc:
        hidden = isinstance(exc, (pickle.UnpicklingError, SafetensorError))  # said in full
        raise _load_error(exc, what, argument, pretrained, is_dir) from (None if hidden else exc)
    where = f"the {what} model `{argument}`='{pretrained}'"
    replaced = _replaced_head(info.get("mismatched_keys", ()), num_classes, where)
    return LoadedNetwork(net.float(), replaced)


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
