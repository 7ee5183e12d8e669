"""Bring your own network: :func:`wrap_module` puts any ``nn.Module`` under the contract."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

import torch
from torch import nn

from robustseg.errors import ConfigError
from robustseg.models._outputs import check_dense_logits
from robustseg.models._tinynet import TinyConvNet
from robustseg.models.base import IMAGENET_MEAN, IMAGENET_STD, LayerTap, SegModel
from robustseg.models.class_map import ClassMap
from robustseg.registry import MODELS
from robustseg.validation import close_names

__all__ = ["WrappedModule", "check_layer_aliases", "wrap_module"]

# Keys looked up, in order, when a module returns a dict / ModelOutput and no output_key is set.
_LOGIT_KEYS = ("logits", "out")


@MODELS.register("module", description="Your own nn.Module, wrapped into the SegModel contract.")
class WrappedModule(SegModel):
    """A user's ``nn.Module`` as a :class:`SegModel`.

    The module (``self.net``) receives normalised images ``[B, 3, H, W]`` and returns logits
    ``[B, num_classes, h, w]`` at any resolution (upsampled bilinearly to ``H, W``): a
    tensor, a dict or ``ModelOutput`` (key ``output_key``, else ``"logits"``, else ``"out"``
    as torchvision's segmentation models return), or a tuple/list whose first element is
    the logits.

    Args:
        module: the network, or a callable building it from ``num_classes`` (e.g. its class).
        num_classes: number of output classes; the module's output is checked against it.
        mean: per-channel normalisation mean (pixel space [0, 1]); ImageNet's by default.
        std: per-channel normalisation standard deviation.
        layer_aliases: alias -> module path inside ``module`` (as in its ``named_modules()``),
            e.g. ``{"encoder.stage1": "backbone.layer1", "decoder": "head.0"}``; a
            :class:`LayerTap` with a path inside ``module`` is accepted too.
        output_key: the key (or attribute) holding the logits in the module's output.
        check_inputs: validate every input batch (shape, dtype, NaN, range).
        class_map: map the module's own classes onto the ``num_classes`` dataset classes
            (see :class:`~robustseg.models.class_map.ClassMap`); needs ``model_classes``.
        model_classes: the module's class names in output order, or their number.

    Raises:
        ConfigError: ``module`` is not a module, an alias names no submodule, or (at the first
            forward) the output has no logits or the wrong number of channels.

    Example:
        >>> import torch
        >>> net = torch.nn.Conv2d(3, 2, kernel_size=3, padding=1)
        >>> WrappedModule(net, num_classes=2)(torch.rand(1, 3, 8, 8)).shape
        torch.Size([1, 2, 8, 8])
    """

    tiny_kwargs: ClassVar[dict[str, Any]] = {
        "module": TinyConvNet,
        "layer_aliases": dict(TinyConvNet.ALIASES),
    }

    def __init__(
        self,
        module: nn.Module | Callable[[int], nn.Module],
        num_classes: int,
        *,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        layer_aliases: Mapping[str, str | LayerTap] | None = None,
        output_key: str | None = None,
        check_inputs: bool = True,
        class_map: Any = None,
        model_classes: Sequence[str] | int | None = None,
    ) -> None:
        super().__init__(num_classes, mean=mean, std=std, check_inputs=check_inputs)
        self.classes = _class_map(class_map, num_classes, model_classes)
        if not isinstance(module, nn.Module):
            if not callable(module):
                raise ConfigError(
                    f"Expected argument `module` to be a torch.nn.Module, but got "
                    f"{type(module).__name__}"
                )
            built = module(num_classes)
            if not isinstance(built, nn.Module):
                raise ConfigError(
                    f"Expected argument `module` to build a torch.nn.Module from num_classes, "
                    f"but it returned {type(built).__name__}"
                )
            module = built
        if output_key is not None and (not isinstance(output_key, str) or not output_key):
            raise ConfigError(
                f"Expected argument `output_key` to be None or a str, but got {output_key!r}"
            )
        self.net = module
        self.output_key = output_key
        self._aliases = check_layer_aliases(self.net, layer_aliases or {})

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        """The wrapped module's logits for normalised images.

        Raises:
            ConfigError: the output holds no logits tensor ``[B, num_classes, h, w]``.
        """
        output = self.net(x_normalized)
        logits = check_dense_logits(
            self._logits(output), x_normalized.shape[0], what="the wrapped module", returned=output
        )
        if self.classes is not None:
            return self.classes(logits)
        if logits.shape[1] != self.num_classes:
            raise ConfigError(
                f"Expected the wrapped module to output `num_classes`={self.num_classes} "
                f"channels, but got {logits.shape[1]} (shape {list(logits.shape)})",
                hint=f"pass num_classes={logits.shape[1]} or resize the module's head",
            )
        return logits

    def _logits(self, output: Any) -> torch.Tensor:
        value: Any
        if self.output_key is not None:
            key = self.output_key
            if isinstance(output, Mapping) and key in output:
                value = output[key]
            elif not isinstance(output, Mapping) and hasattr(output, key):
                value = getattr(output, key)
            else:
                keys = list(output) if isinstance(output, Mapping) else type(output).__name__
                raise ConfigError(
                    f"Expected the wrapped module's output to have `output_key`={key!r}, but "
                    f"got {keys}"
                )
        elif isinstance(output, torch.Tensor):
            value = output
        elif isinstance(output, Mapping):
            found = [k for k in _LOGIT_KEYS if k in output]
            if not found:
                raise ConfigError(
                    f"Expected the wrapped module's output dict to have a key 'logits' or "
                    f"'out', but got keys {list(output)}",
                    hint="pass output_key= naming the logits",
                )
            value = output[found[0]]
        elif isinstance(output, (tuple, list)) and output:
            value = output[0]
        else:
            raise ConfigError(
                "Expected the wrapped module to return a tensor, a dict or a tuple, but got "
                f"{type(output).__name__}"
            )
        if not isinstance(value, torch.Tensor):
            raise ConfigError(
                f"Expected the wrapped module's logits to be a tensor, but got "
                f"{type(value).__name__}"
            )
        return value

    def layer_aliases(self) -> dict[str, LayerTap]:
        """The aliases given as ``layer_aliases`` (paths prefixed with ``net.``)."""
        return dict(self._aliases)


def _class_map(
    class_map: Any, num_classes: int, model_classes: Sequence[str] | int | None
) -> ClassMap | None:
    if class_map is None:
        return None
    if isinstance(model_classes, int) and not isinstance(model_classes, bool):
        model_classes = [str(i) for i in range(model_classes)]
    if not isinstance(model_classes, Sequence) or isinstance(model_classes, str):
        raise ConfigError(
            "Expected argument `model_classes` (the module's class names, or their number) "
            f"with `class_map`, but got {model_classes!r}"
        )
    return ClassMap(class_map, num_classes, model_classes)


def check_layer_aliases(
    net: nn.Module, aliases: Mapping[str, str | LayerTap], prefix: str = "net"
) -> dict[str, LayerTap]:
    """Layer aliases naming submodules of ``net``, as taps of the model holding it.

    Args:
        net: the network.
        aliases: alias -> module path in ``net.named_modules()`` (or a :class:`LayerTap`).
        prefix: the attribute path of ``net`` in the model; tap paths get it in front.

    Returns:
        alias -> :class:`LayerTap` with the prefixed path.

    Raises:
        ConfigError: not a mapping, an empty alias or path, or a path naming no submodule
            (with suggestions).
    """
    if not isinstance(aliases, Mapping):
        raise ConfigError(
            "Expected argument `layer_aliases` to be a dict {alias: module path}, but got "
            f"{type(aliases).__name__}"
        )
    if aliases and isinstance(net, torch.jit.ScriptModule):
        raise ConfigError(
            "Expected no `layer_aliases` for a TorchScript module, but got "
            f"{sorted(aliases)}: scripted modules take no forward hooks, so no hidden "
            "layer can be tapped",
            hint="use the Python module (e.g. the `factory` entry) to tap hidden layers",
        )
    paths = [name for name, _ in net.named_modules() if name]
    known = set(paths)
    taps: dict[str, LayerTap] = {}
    for alias, target in aliases.items():
        tap = target if isinstance(target, LayerTap) else LayerTap(target)
        if not isinstance(alias, str) or not alias:
            raise ConfigError(f"Expected layer aliases to be non-empty str, but got {alias!r}")
        if not isinstance(tap.path, str) or not tap.path:
            raise ConfigError(
                f"Expected `layer_aliases[{alias!r}]` to be a non-empty module path, but "
                f"got {tap.path!r}"
            )
        if tap.path not in known:
            close = close_names(tap.path, paths, n=3)
            more = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
            raise ConfigError(
                f"Expected `layer_aliases[{alias!r}]` to name a submodule of the wrapped "
                f"module, but '{tap.path}' is not one.{more}",
                hint="module paths are those of module.named_modules()",
            )
        taps[alias] = LayerTap(f"{prefix}.{tap.path}", tap.transform)
    return taps


def wrap_module(
    module: nn.Module | Callable[[int], nn.Module], num_classes: int, **options: Any
) -> SegModel:
    """Wrap a user's network into a :class:`SegModel` (same as ``MODELS.create("module", ...)``).

    Args:
        module: the network (receives normalised images), or a callable building it from
            ``num_classes``.
        num_classes: number of output classes.
        **options: the keyword arguments of :class:`WrappedModule`: ``mean`` and ``std``
            (normalisation in pixel space; ImageNet's by default), ``layer_aliases`` (alias
            -> module path inside ``module``, e.g. ``{"encoder.stage1": "backbone.layer1",
            "decoder": "classifier.0"}``), ``output_key`` (where the logits are in a dict /
            ``ModelOutput`` output; default ``"logits"``, then ``"out"``; tuples give their
            first element) and ``check_inputs``.

    Returns:
        A :class:`WrappedModule`; the network is its ``net`` attribute.

    Raises:
        ConfigError: see :class:`WrappedModule`.

    Example:
        >>> import torch
        >>> net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3, padding=1), torch.nn.ReLU(),
        ...                           torch.nn.Conv2d(4, 2, 1))
        >>> model = wrap_module(net, num_classes=2, layer_aliases={"decoder": "1"})
        >>> logits, feats = model.forward_features(torch.rand(1, 3, 8, 8), ["decoder"])
        >>> logits.shape, feats["decoder"].shape
        (torch.Size([1, 2, 8, 8]), torch.Size([1, 4, 8, 8]))
    """
    return WrappedModule(module, num_classes, **options)
