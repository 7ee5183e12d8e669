"""Train/eval mode for a block, with every submodule's own mode restored after."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager

from torch import nn

__all__ = ["eval_mode", "module_mode", "train_mode"]


@contextmanager
def module_mode(model: nn.Module, *, training: bool) -> Iterator[None]:
    """Put ``model`` in train or eval mode for the block, then restore each module's own mode.

    Restoring per module (rather than calling ``model.train(previous)``) keeps submodules a
    user froze in eval mode (for example, frozen BatchNorm) as they were.
    """
    saved = [(module, module.training) for module in model.modules()]
    model.train(training)
    try:
        yield
    finally:
        for module, mode in saved:
            module.training = mode


def eval_mode(model: nn.Module) -> AbstractContextManager[None]:
    """``model`` in eval mode for the block; every submodule's mode restored after."""
    return module_mode(model, training=False)


def train_mode(model: nn.Module) -> AbstractContextManager[None]:
    """``model`` in train mode for the block; every submodule's mode restored after."""
    return module_mode(model, training=True)
