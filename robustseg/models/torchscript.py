"""A TorchScript file as a model entry: the ``torchscript`` model (explicit opt-in, it is code)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from robustseg.errors import CheckpointError, ConfigError
from robustseg.models.base import SegModel
from robustseg.models.wrap import wrap_module
from robustseg.registry import MODELS
from robustseg.validation import check_positive_int, parse_bool

__all__ = ["from_torchscript", "tiny_files"]


@MODELS.register(
    "torchscript",
    description="A TorchScript file (torch.jit.save); needs trust_code=true, it is code.",
)
def from_torchscript(
    path: str, num_classes: int, *, trust_code: bool = False, **options: Any
) -> SegModel:
    """A TorchScript network (``torch.jit.save``) wrapped under the :class:`SegModel` contract.

    A TorchScript file is a program: loading it runs its code. It is loaded only with
    ``trust_code=True``; without it nothing is read. A scripted module takes no forward
    hooks, so it has no hidden layers to tap (``layer_aliases`` is refused; defenses on
    hidden features need the Python module, e.g. through the ``factory`` entry). The
    network receives normalised images and returns logits, as for
    :func:`~robustseg.models.wrap_module`. Checkpoints record ``path``: rebuilding the
    model needs the file again (its code is its architecture).

    Args:
        path: the ``.pt`` / ``.ts`` file written by ``torch.jit.save``.
        num_classes: number of dataset classes.
        trust_code: the explicit opt-in to run the file's code.
        **options: :class:`~robustseg.models.WrappedModule` options (``mean``, ``std``,
            ``layer_aliases``, ``output_key``, ``class_map``, ``model_classes``,
            ``check_inputs``).

    Returns:
        A :class:`~robustseg.models.WrappedModule` around the scripted module.

    Raises:
        ConfigError: ``trust_code`` is not true (the message says why), or bad options.
        CheckpointError: a missing file, or one that is not TorchScript.
    """
    check_positive_int(num_classes, "num_classes")
    if not isinstance(path, (str, os.PathLike)) or not str(path):
        raise ConfigError(f"Expected argument `path` to be a TorchScript file, but got {path!r}")
    file = Path(path).expanduser()
    if not parse_bool("trust_code", trust_code):
        raise ConfigError(
            f"Refusing to load the TorchScript file `path`='{path}' without `trust_code`=true: "
            "TorchScript is code, and loading it runs it",
            hint="pass trust_code=true only for files you trust (or export the weights as "
            "safetensors and use an architecture entry)",
        )
    if not file.is_file():
        raise CheckpointError(
            f"Expected `path`='{path}' to be a TorchScript file, but it does not exist"
        )
    try:
        net = torch.jit.load(str(file), map_location="cpu")
    except (RuntimeError, ValueError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise CheckpointError(
            f"Cannot load `path`='{path}' as TorchScript: {type(exc).__name__}: {first}",
            hint="write the file with torch.jit.save(torch.jit.script(net), path)",
        ) from None
    return wrap_module(net, num_classes, **options)


def tiny_files(folder: Path, num_classes: int) -> dict[str, Any]:
    """Write a tiny TorchScript network into ``folder``; the entry's test arguments for it."""
    from robustseg.models._tinynet import TinyConvNet

    path = Path(folder) / f"tiny_torchscript_{num_classes}.pt"
    torch.jit.save(torch.jit.script(TinyConvNet(num_classes).eval()), str(path))
    return {"path": str(path), "trust_code": True}


from_torchscript.tiny_files = tiny_files  # type: ignore[attr-defined]
#: TorchScript modules take no forward hooks: no hidden layers to tap (``hidden-at`` and
#: feature attacks need a Python module).
from_torchscript.taps_layers = False  # type: ignore[attr-defined]
