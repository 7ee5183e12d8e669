"""Model checkpoints: safetensors weights plus a JSON sidecar that can rebuild the model.

A checkpoint ``NAME.safetensors`` holds the model's ``state_dict`` (safetensors: no pickle,
nothing executed at load time); its robustseg metadata (JSON) is embedded in the safetensors
header, so the weights and their description can never disagree, and written again next to
it as ``NAME.json`` for people and tools. The metadata records the model's registry name and
keyword arguments (see :func:`robustseg.models.build.build_model`), its class and number of classes,
the versions of robustseg, torch, transformers and segmentation-models-pytorch, and whatever
the caller adds (the engine adds the defense, datasets, train config, its hash, the epoch and
the best metric). Files are written atomically (temporary file + ``os.replace``).

Both files carry digests (:mod:`robustseg._digest`): the header records the checkpoint's
content digest (:func:`~robustseg.models.safetensors_file.content_digest`), checked every
time the checkpoint is read, so a damaged or edited checkpoint is refused even when it was
handed over alone; the sidecar records the same digest (``content_sha256``) and its own
(``record_sha256``), which :func:`checkpoint_verdict` checks for a caller that owns both
files (the bench's cache). A checkpoint written before digests were recorded loads as before.

Example:
    >>> import tempfile, torch
    >>> from pathlib import Path
    >>> from robustseg.models.build import build_model
    >>> from robustseg.models.checkpoint import load_model, save_model
    >>> model = build_model("segformer", variant="tiny", num_classes=2).eval()
    >>> path = save_model(model, Path(tempfile.mkdtemp()) / "model.safetensors")
    >>> again, meta = load_model(path)
    >>> x = torch.rand(1, 3, 32, 32)
    >>> bool(torch.equal(model(x), again(x))), meta["model"]["name"]
    (True, 'segformer')
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from robustseg._atomic import atomic_write_text, json_ready, json_text
from robustseg._digest import Verdict, record_verdict, sign
from robustseg._provenance import library_versions
from robustseg._version import __version__
from robustseg.errors import CheckpointError, RobustSegError
from robustseg.models._weights import state_problems
from robustseg.models.build import SPEC_ATTRIBUTE, model_spec
from robustseg.models.safetensors_file import (
    read_safetensors,
    recorded_digest,
    safetensors_verdict,
    write_safetensors,
)
from robustseg.registry import MODELS

__all__ = [
    "FORMAT",
    "checkpoint_verdict",
    "load_model",
    "load_state",
    "model_metadata",
    "read_metadata",
    "save_model",
    "versions",
]

#: ``metadata["format"]`` of robustseg checkpoints.
FORMAT = "robustseg-checkpoint/1"


def versions() -> dict[str, str | None]:
    """Versions of robustseg, torch, transformers, segmentation-models-pytorch and others."""
    found = library_versions()
    found["robustseg"] = __version__
    found["torch"] = torch.__version__
    return found


def model_metadata(model: nn.Module) -> dict[str, Any]:
    """What a checkpoint records about ``model``: spec, architecture, class, number of classes.

    ``architecture`` (when the model has an ``architecture()`` method, as every built-in
    model class does, and was made by its own class's entry) holds the keyword arguments
    that replace the recorded ones when the model is rebuilt: the network's full
    configuration instead of the directory, hub id or weights file it was first loaded from,
    so :func:`load_model` needs none of them.
    """
    cls = type(model)
    meta = {
        **(model_spec(model) or {"name": None, "kwargs": None}),
        "class": f"{cls.__module__}.{cls.__qualname__}",
        "num_classes": getattr(model, "num_classes", None),
    }
    architecture = getattr(model, "architecture", None)
    if callable(architecture) and _made_by_its_class(model, meta.get("name")):
        meta["architecture"] = json_ready(architecture())
    return meta


def _made_by_its_class(model: nn.Module, name: Any) -> bool:
    """Whether the entry ``name`` is the model's own class (not a factory returning it)."""
    if not isinstance(name, str):
        return False
    try:
        return MODELS.get(name) is type(model)
    except RobustSegError:
        return False


def save_model(
    model: nn.Module, path: str | Path, *, metadata: Mapping[str, Any] | None = None
) -> Path:
    """Save ``model``'s weights to ``path`` (safetensors) and a sidecar ``.json`` next to it.

    Args:
        model: the model; built with :func:`~robustseg.models.build.build_model` it can be rebuilt
            by :func:`load_model`, otherwise it can be loaded with :func:`load_state`.
        path: the ``.safetensors`` file to write (folders are created).
        metadata: extra JSON-serialisable entries for the sidecar (NaN becomes null).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        CheckpointError: ``path`` does not end in ``.safetensors``.
    """
    path = Path(path)
    if path.suffix != ".safetensors":
        raise CheckpointError(
            f"Expected a checkpoint path ending in .safetensors, but got '{path}'"
        )
    meta = {
        "format": FORMAT,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "model": model_metadata(model),
        "versions": versions(),
        **dict(metadata or {}),
    }
    digest = write_safetensors(path, model.state_dict(), meta)
    sidecar = sign({**meta, "content_sha256": digest})
    atomic_write_text(path.with_suffix(".json"), json_text(sidecar, indent=2) + "\n")
    return path


def checkpoint_verdict(path: str | Path) -> tuple[Path, Verdict]:
    """Whether a checkpoint and its sidecar are the files :func:`save_model` wrote.

    The sidecar must match its own digest and name the checkpoint's content digest, and
    the checkpoint must match the digest in its header.

    Args:
        path: the ``.safetensors`` checkpoint (its sidecar ``.json`` beside it).

    Returns:
        The first of the two files that is not intact and its verdict, or ``(path,
        Verdict.INTACT)``.

    Raises:
        CheckpointError: the checkpoint is missing or not a safetensors file.
    """
    path = Path(path)
    sidecar = path.with_suffix(".json")
    try:
        record = json.loads(sidecar.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return sidecar, Verdict.MISMATCH
    verdict = record_verdict(record) if isinstance(record, dict) else Verdict.MISMATCH
    if verdict is not Verdict.INTACT:
        return sidecar, verdict
    if record.get("content_sha256") != recorded_digest(path):
        return sidecar, Verdict.MISMATCH  # the sidecar of another checkpoint
    return path, safetensors_verdict(path)


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The metadata embedded in a checkpoint (without loading its tensors).

    Raises:
        CheckpointError: missing or corrupt file, or not a robustseg checkpoint.
    """
    _, metadata = read_safetensors(Path(path), load_tensors=False)
    if metadata is None:
        raise CheckpointError(
            f"Checkpoint file '{path}' has no robustseg metadata",
            hint="a plain safetensors state_dict can be loaded with load_state(model, path)",
        )
    if not isinstance(metadata, dict) or not isinstance(metadata.get("model", {}), dict):
        raise CheckpointError(
            f"Checkpoint file '{path}' has corrupt metadata: expected a JSON object with a "
            f"`model` object, but got {type(metadata).__name__}"
            + ("" if not isinstance(metadata, dict) else f" with `model` = {metadata['model']!r}")
        )
    return metadata


def _describe_model(meta: Mapping[str, Any]) -> str:
    model = meta.get("model") or {}
    kwargs = model.get("kwargs") or {}
    args = ", ".join(f"{k}={v!r}" for k, v in kwargs.items())
    return f"{model.get('name') or model.get('class') or 'an unknown model'}({args})"


def load_state(
    model: nn.Module, path: str | Path, *, map_location: str | torch.device = "cpu"
) -> dict[str, Any]:
    """Load a checkpoint's weights into an existing ``model`` (strict).

    Args:
        model: a model of the same architecture.
        path: the ``.safetensors`` checkpoint.
        map_location: device the tensors are read to.

    Returns:
        The checkpoint's metadata (``{}`` for a plain safetensors file).

    Raises:
        CheckpointError: missing/corrupt file, or weights that do not fit the model (missing
            or unexpected keys, different shapes), naming the first differences.
    """
    path = Path(path)
    tensors, metadata = read_safetensors(path, device=str(map_location))
    metadata = metadata or {}
    problems = state_problems(model.state_dict(), tensors, "checkpoint")
    if problems:
        raise CheckpointError(
            f"Checkpoint '{path}' does not fit model {type(model).__name__}: "
            f"{'; '.join(problems)}. The checkpoint is from {_describe_model(metadata)}",
            hint="build the model the checkpoint was trained with, or use load_model(path)",
        )
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"Checkpoint '{path}' does not fit the model: {exc}") from None
    return metadata


def load_model(
    path: str | Path, map_location: str | torch.device = "cpu"
) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild the model of a checkpoint and load its weights.

    The model is rebuilt with ``MODELS.create(name, **kwargs)`` from the spec recorded when
    it was made (``metadata["model"]``: ``name`` and ``kwargs``, see
    :func:`~robustseg.models.build.model_spec`), with the recorded ``architecture``
    arguments on top (the network's own configuration in place of the directory, hub id or
    weights file it came from: the weights come from the checkpoint, nothing is read from
    elsewhere or downloaded). Checkpoints without ``architecture`` (older ones) get a
    recorded ``pretrained`` argument replaced by ``None``. The model is returned in eval mode
    on ``map_location``.

    Args:
        path: the ``.safetensors`` checkpoint (a sidecar ``.json`` path works too).
        map_location: device for the model.

    Returns:
        ``(model, metadata)``.

    Raises:
        CheckpointError: missing or corrupt file, no model spec recorded, a model that cannot
            be rebuilt, or weights that do not fit the rebuilt model.
    """
    path = Path(path)
    if path.suffix == ".json":
        path = path.with_suffix(".safetensors")
    metadata = read_metadata(path)
    spec = metadata.get("model") or {}
    name, kwargs = spec.get("name"), spec.get("kwargs")
    if not name or not isinstance(kwargs, dict):
        raise CheckpointError(
            f"Checkpoint '{path}' does not record how to build its model "
            f"({spec.get('class', 'unknown class')})",
            hint="build the model yourself and call load_state(model, path)",
        )
    kwargs = dict(kwargs)
    architecture = spec.get("architecture")
    if isinstance(architecture, dict):
        kwargs.update(architecture)
    elif kwargs.get("pretrained") is not None:
        kwargs["pretrained"] = None
    try:
        model: nn.Module = MODELS.create(name, **kwargs)
    except RobustSegError as exc:
        raise CheckpointError(
            f"Cannot rebuild the model of checkpoint '{path}' ({_describe_model(metadata)}): "
            f"{exc.message}",
            hint=exc.hint,
        ) from exc
    # The spec as recorded (with its own `pretrained`), so that saving again records it too.
    setattr(model, SPEC_ATTRIBUTE, {"name": name, "args": dict(spec["kwargs"])})
    load_state(model, path, map_location="cpu")
    model.to(map_location)
    model.eval()
    return model, metadata
