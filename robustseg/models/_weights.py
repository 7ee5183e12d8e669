"""Reading a user's weights file safely and fitting it to a network, naming the keys at fault."""

from __future__ import annotations

import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from robustseg.errors import CheckpointError

__all__ = ["fit_state_dict", "load_weights", "read_weights", "state_problems"]

# Wrappers around the state dict (Lightning, many training scripts) and key prefixes added by
# wrappers (Lightning's `self.model`, DataParallel / DDP's `module.`), tried in this order.
_WRAPPER_KEYS = ("state_dict", "model_state_dict", "model")
_PREFIXES = ("model.", "module.", "net.", "model.module.")
_SHOWN = 5


def _unpickler_reason(exc: Exception) -> str:
    for line in str(exc).splitlines():
        if "WeightsUnpickler error:" in line:
            return line.split("WeightsUnpickler error:", 1)[1].strip()
    return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"


def read_weights(path: str | Path, *, what: str = "weights") -> dict[str, torch.Tensor]:
    """The tensors of a weights file: safetensors, or a torch file read with ``weights_only``.

    A torch (pickle) file is read with ``torch.load(weights_only=True)``: a file that needs
    anything beyond tensors and plain containers to load is refused and nothing in it runs.
    Wrapper dicts (``{"state_dict": ...}`` as Lightning writes, ``model_state_dict``,
    ``model``) are unwrapped.

    Args:
        path: the file.
        what: the argument name used in error messages.

    Returns:
        Key -> tensor.

    Raises:
        CheckpointError: a missing file, a pickle that needs code to load, or a file that
            holds no state dict of tensors.
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise CheckpointError(
            f"Expected `{what}` to be a weights file, but '{path}' does not exist"
        )
    with path.open("rb") as handle:
        head = handle.read(8)
    pickled = head[:1] == b"\x80" or head[:2] == b"PK"  # protocol-2+ pickle, torch zip
    if path.suffix == ".safetensors" or (len(head) == 8 and not pickled):
        from safetensors.torch import load_file

        try:
            return dict(load_file(str(path)))
        except Exception as exc:  # safetensors raises several unrelated types
            raise CheckpointError(
                f"Weights file `{what}`='{path}' is not a readable safetensors file: "
                f"{type(exc).__name__}: {exc}"
            ) from None
    try:
        loaded = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(
            f"Refusing to load `{what}`='{path}': the pickle needs code execution to load "
            f"({_unpickler_reason(exc)}); nothing in it was run",
            hint="only load files you trust; save a plain state_dict (torch.save("
            "model.state_dict(), path)) or safetensors instead",
        ) from None
    except (OSError, RuntimeError, EOFError, ValueError) as exc:
        raise CheckpointError(
            f"Cannot read weights file `{what}`='{path}': {type(exc).__name__}: {exc}"
        ) from None
    return _unwrap(loaded, path, what)


def _unwrap(loaded: Any, path: Path, what: str) -> dict[str, torch.Tensor]:
    for _ in range(3):
        if not isinstance(loaded, Mapping):
            break
        if loaded and all(isinstance(v, torch.Tensor) for v in loaded.values()):
            return {str(k): v for k, v in loaded.items()}
        inner = next((loaded[k] for k in _WRAPPER_KEYS if isinstance(loaded.get(k), Mapping)), None)
        if inner is None:
            break
        loaded = inner
    found = sorted(loaded)[:_SHOWN] if isinstance(loaded, Mapping) else type(loaded).__name__
    raise CheckpointError(
        f"Expected `{what}`='{path}' to hold a state dict of tensors (or a dict with a "
        f"'state_dict' entry), but got {found}"
    )


def _strip(state: Mapping[str, torch.Tensor], expected: set[str]) -> dict[str, torch.Tensor]:
    """``state`` with the wrapper prefix removed that makes its keys fit ``expected`` best."""
    best = dict(state)
    best_hits = len(set(best) & expected)
    for prefix in _PREFIXES:
        candidate = {k[len(prefix) :] if k.startswith(prefix) else k: v for k, v in state.items()}
        hits = len(set(candidate) & expected)
        if hits > best_hits:
            best, best_hits = candidate, hits
    return best


def _listed(keys: list[str]) -> str:
    more = f" and {len(keys) - _SHOWN} more" if len(keys) > _SHOWN else ""
    return ", ".join(keys[:_SHOWN]) + more


def state_problems(
    expected: Mapping[str, torch.Tensor], given: Mapping[str, torch.Tensor], file: str = "file"
) -> list[str]:
    """What keeps ``given`` from loading into a model whose state dict is ``expected``.

    Args:
        expected: the model's ``state_dict()``.
        given: the tensors of the file.
        file: what the file is called in the messages (``"file"``, ``"checkpoint"``).

    Returns:
        One line per kind of problem (shape mismatches, float/integer mismatches, keys
        missing, unexpected keys), each naming the first keys; empty when it fits.
    """
    shapes = [
        f"{k}: {file} {list(given[k].shape)} vs model {list(v.shape)}"
        for k, v in expected.items()
        if k in given and given[k].shape != v.shape
    ]
    # Float precision may differ (the tensor is cast, as load_state_dict does); a float
    # parameter stored as integers (or the reverse) is not the same weights.
    kinds = [
        f"{k}: {file} dtype {given[k].dtype} vs model {v.dtype}"
        for k, v in expected.items()
        if k in given and given[k].is_floating_point() != v.is_floating_point()
    ]
    missing = [k for k in expected if k not in given]
    unexpected = [k for k in given if k not in expected]
    groups = (
        ("shape mismatches", shapes),
        ("dtype mismatches", kinds),
        ("keys missing", missing),
        ("unexpected keys", unexpected),
    )
    return [f"{len(keys)} {label}: {_listed(keys)}" for label, keys in groups if keys]


def fit_state_dict(
    net: nn.Module, state: Mapping[str, torch.Tensor], *, source: str
) -> dict[str, torch.Tensor]:
    """``state`` with its prefix fitted to ``net``, checked key by key and shape by shape.

    Args:
        net: the network the weights are for.
        state: key -> tensor as read from the file.
        source: how the file is named in the error.

    Returns:
        The state dict ready for ``net.load_state_dict(..., strict=True)``.

    Raises:
        CheckpointError: missing, unexpected or mis-shaped keys, each group named
            (see :func:`state_problems`).
    """
    expected = net.state_dict()
    fitted = _strip(state, set(expected))
    problems = state_problems(expected, fitted)
    if problems:
        raise CheckpointError(
            f"Weights {source} do not fit the architecture: {'; '.join(problems)}",
            hint="check the architecture arguments (arch, encoder, depth, channels, "
            "num_classes) against the model the file was saved from",
        )
    return fitted


def load_weights(net: nn.Module, path: str | Path, *, what: str = "weights") -> None:
    """Read ``path`` (:func:`read_weights`) and load it into ``net`` strictly.

    Raises:
        CheckpointError: see :func:`read_weights` and :func:`fit_state_dict`.
    """
    state = read_weights(path, what=what)
    fitted = fit_state_dict(net, state, source=f"`{what}`='{path}'")
    net.load_state_dict(fitted, strict=True)
