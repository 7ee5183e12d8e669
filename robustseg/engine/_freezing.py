"""Frozen parts of a model during training (``TrainConfig.freeze``): :class:`Frozen`.

A part is named by a layer alias of the model (``encoder.stage1``, see
``SegModel.layer_names()``), a module path (as in ``named_modules()``) or a glob of either
(aliases first, as ``SegModel.resolve_layers`` does). Its parameters get
``requires_grad=False`` (the optimiser leaves them out) and its BatchNorm layers run in eval
mode on every forward pass, so their running statistics do not move either.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Sequence
from typing import Any

from torch import nn
from torch.utils.hooks import RemovableHandle

from robustseg.errors import ConfigError
from robustseg.validation import unknown_choice

__all__ = ["Frozen", "resolve_frozen"]


def _aliases(model: nn.Module) -> dict[str, str]:
    """Alias -> tapped module path of a SegModel (``{}`` for a plain module)."""
    method = getattr(model, "layer_aliases", None)
    return {name: tap.path for name, tap in method().items()} if callable(method) else {}


def _matches(item: str, aliases: dict[str, str], paths: list[str]) -> list[str]:
    if item in aliases or item in paths:
        return [item]
    if any(ch in item for ch in "*?["):
        found = [a for a in aliases if fnmatch.fnmatchcase(a, item)]
        return found or [p for p in paths if fnmatch.fnmatchcase(p, item)]
    return []


def _alias_path(model: nn.Module, alias: str, aliases: dict[str, str]) -> str:
    """The module an alias owns; refused when other aliases tap the same module."""
    path = aliases[alias]
    sharing = [a for a, p in aliases.items() if p == path]
    if len(sharing) > 1:
        modules = dict(model.named_modules())
        children = (
            [f"{path}.{c}" for c, _ in modules[path].named_children()] if path in modules else []
        )
        raise ConfigError(
            f"Expected the layer alias '{alias}' in `freeze` to own its module, but "
            f"{type(model).__name__} taps '{path}' for {', '.join(sharing)}",
            hint="name module paths instead"
            + (f", e.g. {', '.join(children[:6])}" if children else ""),
        )
    return path


def resolve_frozen(model: nn.Module, names: Sequence[str]) -> dict[str, str]:
    """The module path of every part named in ``names`` (globs expanded), in order.

    Args:
        model: the model (a SegModel, or any module: then module paths only).
        names: layer aliases, module paths or globs of them.

    Returns:
        ``{resolved name: module path}``.

    Raises:
        UnknownNameError: a name that is no alias or module path (with the closest ones).
        ConfigError: an alias whose module other aliases tap too (e.g. an smp encoder whose
            stages are outputs of one module), or a part without parameters.
    """
    aliases = _aliases(model)
    modules = dict(model.named_modules())
    paths = [p for p in modules if p]
    resolved: dict[str, str] = {}
    for item in names:
        found = _matches(item, aliases, paths)
        if not found:
            raise unknown_choice("layer to freeze", item, [*aliases, *paths])
        for name in found:
            path = _alias_path(model, name, aliases) if name in aliases else name
            if path not in modules or not any(True for _ in modules[path].parameters()):
                raise ConfigError(
                    f"Expected the part '{name}' in `freeze` to have parameters, but module "
                    f"'{path}' has none"
                )
            resolved.setdefault(name, path)
    return resolved


def _keep_eval(module: nn.Module, _args: Any) -> None:
    module.training = False


class Frozen:
    """The frozen parts of a model while it trains; :meth:`release` undoes it.

    Args:
        model: the model (on its training device, after any module conversion).
        names: ``TrainConfig.freeze``.

    Attributes:
        parts: ``{resolved name: module path}``.
        parameters: the names of the frozen parameters (as in ``named_parameters()``).

    Raises:
        UnknownNameError, ConfigError: see :func:`resolve_frozen`.
    """

    def __init__(self, model: nn.Module, names: Sequence[str]) -> None:
        self.parts = resolve_frozen(model, names)
        modules = dict(model.named_modules())
        prefixes = tuple(f"{path}." for path in self.parts.values())
        self.parameters = [n for n, _ in model.named_parameters() if n.startswith(prefixes)]
        self._restore: list[tuple[nn.Parameter, bool]] = []
        self._handles: list[RemovableHandle] = []
        for path in dict.fromkeys(self.parts.values()):
            for param in modules[path].parameters():
                self._restore.append((param, param.requires_grad))
                param.requires_grad_(False)
            for module in modules[path].modules():
                if isinstance(module, nn.modules.batchnorm._BatchNorm):
                    module.eval()
                    self._handles.append(module.register_forward_pre_hook(_keep_eval))

    def record(self) -> dict[str, Any]:
        """What the checkpoints record: the parts and how many parameters they hold."""
        return {"parts": dict(self.parts), "parameters": len(self.parameters)}

    def release(self) -> None:
        """Remove the eval-mode hooks and restore the parameters' ``requires_grad``."""
        for handle in self._handles:
            handle.remove()
        for param, flag in self._restore:
            param.requires_grad_(flag)
        self._handles, self._restore = [], []
