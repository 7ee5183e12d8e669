"""A ``module:function`` of your own code as a model entry: the ``factory`` model."""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from torch import nn

from robustseg.errors import ConfigError
from robustseg.models._tinynet import TinyConvNet
from robustseg.models.base import SegModel
from robustseg.models.wrap import wrap_module
from robustseg.registry import MODELS
from robustseg.validation import check_positive_int

__all__ = ["from_factory", "import_factory"]


def import_factory(spec: str) -> Any:
    """The callable named by ``"package.module:function"`` (or ``module:Class.method``).

    Raises:
        ConfigError: not of the form ``module:name``, a module that cannot be imported, or a
            name it does not have.
    """
    if not isinstance(spec, str) or spec.count(":") != 1 or spec.startswith(":"):
        raise ConfigError(
            f"Expected argument `factory` of the form 'package.module:function', but got {spec!r}"
        )
    module_name, attr = spec.split(":")
    try:
        target: Any = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(
            f"Cannot import module '{module_name}' of `factory`='{spec}': {exc}",
            hint="the module must be importable (installed, or on PYTHONPATH)",
        ) from exc
    for part in attr.split("."):
        if not hasattr(target, part):
            raise ConfigError(f"Module '{module_name}' has no `{attr}` (from `factory`='{spec}')")
        target = getattr(target, part)
    if not callable(target):
        raise ConfigError(f"Expected `factory`='{spec}' to name a callable, but got {target!r}")
    return target


@MODELS.register(
    "factory",
    description="Your own code: a 'module:function' returning an nn.Module or a SegModel.",
)
def from_factory(
    factory: str, num_classes: int, *, args: Mapping[str, Any] | None = None, **options: Any
) -> SegModel:
    """Build a model with a function of your own code, named ``"package.module:function"``.

    The function is called as ``function(num_classes=num_classes, **args)``. A
    :class:`SegModel` it returns is used as it is (``options`` must then be empty); an
    ``nn.Module`` (receiving normalised images, returning logits) is wrapped with
    :func:`~robustseg.models.wrap_module` and ``options``. The spec (``factory`` and ``args``)
    is plain text, so checkpoints rebuild the model by calling the function again.

    Args:
        factory: ``"package.module:function"``, importable where the model is built.
        num_classes: number of dataset classes.
        args: further keyword arguments of the function.
        **options: :class:`~robustseg.models.WrappedModule` options (``mean``, ``std``,
            ``layer_aliases``, ``output_key``, ``class_map``, ``model_classes``,
            ``check_inputs``).

    Returns:
        The model.

    Raises:
        ConfigError: a bad ``factory``, a function that fails or returns something else than
            a module, a SegModel with another ``num_classes``, or options for a SegModel.

    Example:
        >>> import torch
        >>> from robustseg import MODELS
        >>> model = MODELS.create("factory", num_classes=2, **from_factory.tiny_kwargs)
        >>> model(torch.rand(1, 3, 16, 16)).shape
        torch.Size([1, 2, 16, 16])
    """
    check_positive_int(num_classes, "num_classes")
    function = import_factory(factory)
    if args is not None and not isinstance(args, Mapping):
        raise ConfigError(f"Expected argument `args` to be a dict, but got {args!r}")
    try:
        built = function(num_classes=num_classes, **dict(args or {}))
    except TypeError as exc:
        raise ConfigError(f"`factory`='{factory}' failed: TypeError: {exc}") from exc
    if isinstance(built, SegModel):
        if options:
            raise ConfigError(
                f"`factory`='{factory}' returned a SegModel, which takes no wrapping options, "
                f"but got {sorted(options)}"
            )
        if built.num_classes != num_classes:
            raise ConfigError(
                f"Expected `factory`='{factory}' to build a model of `num_classes`="
                f"{num_classes}, but it has {built.num_classes}"
            )
        return built
    if not isinstance(built, nn.Module):
        raise ConfigError(
            f"Expected `factory`='{factory}' to return a torch.nn.Module or SegModel, but it "
            f"returned {type(built).__name__}"
        )
    return wrap_module(built, num_classes, **options)


from_factory.tiny_kwargs = {  # type: ignore[attr-defined]
    "factory": f"{TinyConvNet.__module__}:{TinyConvNet.__qualname__}",
    "layer_aliases": dict(TinyConvNet.ALIASES),
}
