"""Build models through ``MODELS``; read back how a model was made, so checkpoints rebuild it."""

from __future__ import annotations

import json
import logging
from typing import Any

import torch
from torch import nn

from robustseg.errors import ConfigError
from robustseg.registry import MODELS, SPEC_ATTRIBUTE
from robustseg.validation import check_seed

__all__ = ["SPEC_ATTRIBUTE", "build_model", "model_spec"]

logger = logging.getLogger(__name__)


def build_model(name: str, /, *, seed: int | None = None, **kwargs: Any) -> nn.Module:
    """Create a model with ``MODELS.create(name, **kwargs)``, optionally from a seed.

    ``MODELS.create`` records on the model how it was made (its name and keyword arguments,
    see :func:`model_spec`); checkpoints store that, so that
    :func:`robustseg.models.checkpoint.load_model` can rebuild the model the same way.
    Keyword arguments that are not JSON-serialisable (for example an ``nn.Module`` given to
    the ``module`` entry) cannot be stored: the model is built, but its checkpoints must be
    loaded into a model you build yourself (:func:`~robustseg.models.checkpoint.load_state`).

    Args:
        name: a ``MODELS`` name, e.g. ``"segformer"``.
        seed: when given, the random initialisation is drawn from ``torch.manual_seed(seed)``
            inside a forked RNG (the global RNG state is left as it was).
        **kwargs: the factory's arguments, e.g. ``variant="tiny", num_classes=2``.

    Returns:
        The model.

    Raises:
        UnknownNameError: unknown model name.
        ConfigError: arguments the factory does not accept, or a seed that is not an int of 64 bits.

    Example:
        >>> from robustseg.models.build import build_model, model_spec
        >>> model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
        >>> model_spec(model)
        {'name': 'segformer', 'kwargs': {'variant': 'tiny', 'num_classes': 2}}
    """
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise ConfigError(f"Expected argument `seed` to be an int or None, but got {seed!r}")
    if seed is None:
        model = MODELS.create(name, **kwargs)
    else:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(check_seed("seed", seed))  # 64 bits, else one clear error
            model = MODELS.create(name, **kwargs)
    if model_spec(model) is None:
        logger.warning(
            "model '%s' was built from arguments that are not JSON-serialisable; its "
            "checkpoints cannot rebuild it (load them with load_state into your own model)",
            name,
        )
    return model


def model_spec(model: nn.Module) -> dict[str, Any] | None:
    """How ``model`` was made, as checkpoints record it: ``{"name": ..., "kwargs": {...}}``.

    Read from the spec ``MODELS.create`` records on the model (attribute
    :data:`SPEC_ATTRIBUTE`, ``{"name": ..., "args": {...}}``).

    Args:
        model: any module.

    Returns:
        The registry name and keyword arguments, or ``None`` for a model not made by
        ``MODELS.create`` or made from arguments that are not JSON-serialisable.
    """
    spec = getattr(model, SPEC_ATTRIBUTE, None)
    if not isinstance(spec, dict) or not isinstance(spec.get("name"), str):
        return None
    args = spec.get("args", {})
    if not isinstance(args, dict):
        return None
    try:
        json.dumps(args, allow_nan=False)
    except (TypeError, ValueError):
        return None
    return {"name": spec["name"], "kwargs": dict(args)}
