"""Activation checkpointing of a SegModel's encoder, for training at large resolutions.

:func:`enable_activation_checkpointing` makes the encoder's blocks recompute their
activations during the backward pass instead of keeping them from the forward pass: less
memory per image (the activations inside each block), one more forward pass of the encoder
per backward. Gradients are unchanged. It applies in train mode with gradients on (the
defenses' training losses); eval-mode passes (attacks, evaluation) run as before.

- A transformers model inside (SegFormer) uses its own ``gradient_checkpointing_enable``
  (non-reentrant) where the model supports it.
- Otherwise each child module of the model's ``encoder`` that has parameters (an smp
  encoder's stem and ResNet stages, say) runs under ``torch.utils.checkpoint``
  (non-reentrant); BatchNorm running statistics are put back after the recomputation, so a
  step updates them once, as without checkpointing.

Example:
    >>> from robustseg.models.build import build_model
    >>> from robustseg.models.activation_checkpointing import enable_activation_checkpointing
    >>> model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    >>> enable_activation_checkpointing(model)
    ['net']
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from robustseg.errors import ConfigError

__all__ = ["enable_activation_checkpointing"]


def _transformers_model(model: nn.Module) -> tuple[str, Any] | None:
    """The first transformers model inside ``model`` that supports checkpointing."""
    for path, module in model.named_modules():
        if getattr(module, "supports_gradient_checkpointing", False) and hasattr(
            module, "gradient_checkpointing_enable"
        ):
            return path, module
    return None


@contextlib.contextmanager
def _buffers_kept(module: nn.Module) -> Iterator[None]:
    """Put ``module``'s buffers (BatchNorm statistics) back as they were after the block."""
    saved = [(buffer, buffer.detach().clone()) for buffer in module.buffers()]
    try:
        yield
    finally:
        with torch.no_grad():
            for buffer, value in saved:
                buffer.copy_(value)


def _checkpointed(module: nn.Module) -> Callable[..., Any]:
    forward = module.forward

    def run(*args: Any, **kwargs: Any) -> Any:
        if not (module.training and torch.is_grad_enabled()):
            return forward(*args, **kwargs)
        return checkpoint(
            forward,
            *args,
            use_reentrant=False,
            context_fn=lambda: (contextlib.nullcontext(), _buffers_kept(module)),
            **kwargs,
        )

    return run


def enable_activation_checkpointing(model: nn.Module) -> list[str]:
    """Checkpoint the activations of ``model``'s encoder blocks (see the module docs).

    Args:
        model: a SegModel (SegFormer, an smp model, or any model with an ``encoder``).

    Returns:
        The module paths checkpointed (``["net"]`` for a transformers model: its own layers).

    Raises:
        ConfigError: neither a transformers model that supports checkpointing nor an
            ``encoder`` module with parameters is inside ``model``.
    """
    found = _transformers_model(model)
    if found is not None:
        path, net = found
        net.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        return [path]
    encoders = [
        (path, module)
        for path, module in model.named_modules()
        if path.split(".")[-1] == "encoder" and any(True for _ in module.parameters())
    ]
    if not encoders:
        raise ConfigError(
            f"Expected a model with an `encoder` module or a transformers model that "
            f"supports gradient checkpointing, but {type(model).__name__} has neither",
            hint="checkpoint your own blocks with torch.utils.checkpoint",
        )
    path, encoder = encoders[0]
    done = []
    for name, child in encoder.named_children():
        if any(True for _ in child.parameters()):
            child.forward = _checkpointed(child)
            done.append(f"{path}.{name}")
    return done
