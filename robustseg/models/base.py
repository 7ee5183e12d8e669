"""The model contract every attack, defense and benchmark relies on: :class:`SegModel`."""

from __future__ import annotations

import fnmatch
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from robustseg.errors import ConfigError
from robustseg.validation import parse_bool

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "LayerTap",
    "SegModel",
    "check_images",
    "unchecked_inputs",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# Inputs may exceed [0, 1] by float rounding only (an attack's clamp is exact, a resize is not).
_RANGE_TOLERANCE = 1e-4


def check_images(x: Any, *, name: str = "images") -> torch.Tensor:
    """Check that ``x`` is a float image batch ``[B, 3, H, W]`` in [0, 1].

    Raises:
        ConfigError: naming ``name`` and what is wrong (type, shape, dtype, NaN, range).
    """
    if not isinstance(x, torch.Tensor):
        raise ConfigError(f"Expected `{name}` to be a torch.Tensor, but got {type(x).__name__}")
    if x.ndim != 4 or x.shape[1] != 3:
        raise ConfigError(
            f"Expected `{name}` of shape [B, 3, H, W], but got {list(x.shape)}",
            hint="images are RGB batches; add a batch dimension with x[None]",
        )
    if not x.is_floating_point():
        raise ConfigError(
            f"Expected `{name}` to be floating point in [0, 1], but got dtype {x.dtype}",
            hint="convert uint8 images with x.float() / 255",
        )
    if x.numel():
        lo, hi = torch.aminmax(x.detach())
        lo_v, hi_v = float(lo), float(hi)
        if lo_v != lo_v or hi_v != hi_v:
            raise ConfigError(f"Expected `{name}` without NaN values, but found NaN")
        if lo_v < -_RANGE_TOLERANCE or hi_v > 1 + _RANGE_TOLERANCE:
            raise ConfigError(
                f"Expected `{name}` in pixel space [0, 1], but got values in "
                f"[{lo_v:.4g}, {hi_v:.4g}]",
                hint="robustseg models normalise internally; pass unnormalised images",
            )
    return x


@contextmanager
def unchecked_inputs(model: nn.Module) -> Iterator[None]:
    """Switch the [0, 1] input checks of every :class:`SegModel` in ``model`` off for the
    block, and back on after.

    For inputs that leave pixel space on purpose: Gaussian noise for randomized smoothing
    (``gaussian`` training, :mod:`robustseg.certify`) is added without clipping, as in
    Cohen et al. 2019. Check the clean images with :func:`check_images` first.
    """
    checked = [m for m in model.modules() if isinstance(m, SegModel) and m.check_inputs]
    for module in checked:
        module.check_inputs = False
    try:
        yield
    finally:
        for module in checked:
            module.check_inputs = True


@dataclass(frozen=True)
class LayerTap:
    """Where a named layer's feature comes from.

    Attributes:
        path: the module path (as in ``named_modules()``) whose forward output is tapped.
        transform: turns the hook's raw output into the feature tensor (for example, picks
            the tensor out of a tuple, or reshapes a token sequence to ``[B, C, h, w]``).
            It receives the module's output and the model input ``x``.
    """

    path: str
    transform: Callable[[Any, torch.Tensor], torch.Tensor] | None = None


def _first_tensor(output: Any) -> torch.Tensor:
    if isinstance(output, torch.Tensor):
        return output
    if isinstance(output, dict):
        output = list(output.values())
    if isinstance(output, (list, tuple)):
        for item in output:
            if isinstance(item, torch.Tensor):
                return item
    raise ConfigError(f"Cannot take a feature tensor from a module output of type {type(output)}")


def _capture(store: dict[str, Any], names: list[str]) -> Callable[..., None]:
    def hook(_module: nn.Module, _inputs: Any, output: Any) -> None:
        for name in names:
            store[name] = output

    return hook


class SegModel(nn.Module):
    """Base class of robustseg's segmentation models.

    The contract every attack, defense and benchmark relies on (docs/library.md lists it
    with the other contracts; docs/own-data.md shows how to wrap a network of your own):

    - ``forward(x)`` takes ``[B, 3, H, W]`` floats in pixel space [0, 1] and returns logits
      ``[B, num_classes, H, W]`` at the input resolution. Normalisation (``mean``/``std``)
      happens inside, so attacks never see it.
    - ``layer_names()`` lists the hidden layers a defense may tap: stable aliases
      (``encoder.stage1`` .. ``encoder.stageN``, ``decoder``) and raw module paths.
    - ``forward_features(x, layers)`` returns the logits and the requested features from
      one forward pass (forward hooks; nothing is recomputed).

    Subclasses implement :meth:`predict` (normalised input -> logits at any resolution)
    and :meth:`layer_aliases`.

    Attributes:
        replaced_head: the tensors that building the model re-initialised because the
            given weights have another number of classes than ``num_classes`` (empty when
            the model is the given weights as they are); ``as-is`` refuses such a model.

    Args:
        num_classes: number of output classes.
        mean: per-channel mean used for normalisation.
        std: per-channel standard deviation used for normalisation.
        check_inputs: validate shape, dtype, NaN and [0, 1] range of every input.
    """

    def __init__(
        self,
        num_classes: int,
        *,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        check_inputs: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(num_classes, int) or isinstance(num_classes, bool) or num_classes < 1:
            raise ConfigError(
                f"Expected argument `num_classes` to be a positive int, but got {num_classes!r}"
            )
        if len(mean) != 3 or len(std) != 3 or any(s <= 0 for s in std):
            raise ConfigError(
                f"Expected `mean` and `std` of 3 values with std > 0, but got {mean}, {std}"
            )
        self.num_classes = num_classes
        self.replaced_head: tuple[str, ...] = ()
        self.check_inputs = parse_bool("check_inputs", check_inputs)
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1))
        self.mean: torch.Tensor
        self.std: torch.Tensor

    # ------------------------------------------------------------------ to implement
    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, C, h, w]`` of normalised images (any resolution ``h, w``)."""
        raise NotImplementedError

    def layer_aliases(self) -> dict[str, LayerTap]:
        """Stable layer aliases (``encoder.stage1`` .., ``decoder``) and where they tap."""
        return {}

    # ------------------------------------------------------------------ the contract
    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """Map pixel-space images to the network's input space."""
        return (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, num_classes, H, W]`` of images ``[B, 3, H, W]`` in [0, 1]."""
        if self.check_inputs:
            check_images(x)
        logits = self.predict(self.normalize(x))
        if logits.shape[-2:] != x.shape[-2:]:
            logits = F.interpolate(logits, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return logits

    def layer_names(self) -> list[str]:
        """Aliases first, then every raw module path (``named_modules``)."""
        aliases = list(self.layer_aliases())
        paths = [name for name, _ in self.named_modules() if name]
        return aliases + [p for p in paths if p not in aliases]

    def resolve_layers(self, layers: str | Iterable[str]) -> list[str]:
        """Expand names and fnmatch globs into known layer names, in the order given.

        Raises:
            ConfigError: a name or glob that matches no layer; the message lists the aliases.
        """
        requested = [layers] if isinstance(layers, str) else list(layers)
        aliases = self.layer_aliases()
        known = self.layer_names()
        known_set = set(known)
        resolved: list[str] = []
        for item in requested:
            if item in known_set:
                matches = [item]
            elif any(ch in item for ch in "*?["):
                # Globs match aliases first; raw paths only if no alias matches.
                matches = [a for a in aliases if fnmatch.fnmatchcase(a, item)] or [
                    p for p in known if fnmatch.fnmatchcase(p, item)
                ]
            else:
                matches = []
            if not matches:
                raise ConfigError(
                    f"Unknown layer '{item}' for model {type(self).__name__}",
                    hint=f"available aliases: {', '.join(aliases) or '(none)'}; raw module "
                    "paths from model.layer_names() work too",
                )
            resolved.extend(m for m in matches if m not in resolved)
        return resolved

    def _tap(self, name: str) -> LayerTap:
        aliases = self.layer_aliases()
        return aliases[name] if name in aliases else LayerTap(name)

    def forward_features(
        self, x: torch.Tensor, layers: str | Iterable[str]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Logits and the requested hidden features from a single forward pass.

        Args:
            x: images ``[B, 3, H, W]`` in [0, 1].
            layers: layer names or globs (see :meth:`layer_names`).

        Returns:
            ``(logits, {layer name: feature tensor})``; features keep their graph, so a loss
            on them back-propagates into the model.
        """
        names = self.resolve_layers(layers)
        if not names:
            return self(x), {}
        modules = dict(self.named_modules())
        captured: dict[str, Any] = {}
        handles = []
        by_path: dict[str, list[str]] = {}
        for name in names:
            by_path.setdefault(self._tap(name).path, []).append(name)
        for path, alias_list in by_path.items():
            if path not in modules:
                raise ConfigError(f"Layer '{alias_list[0]}' taps module '{path}', which is missing")

            handles.append(modules[path].register_forward_hook(_capture(captured, alias_list)))
        try:
            logits = self(x)
        finally:
            for handle in handles:
                handle.remove()
        features: dict[str, torch.Tensor] = {}
        for name in names:
            if name not in captured:
                raise ConfigError(f"Layer '{name}' was not reached in the forward pass")
            tap = self._tap(name)
            out = captured[name]
            features[name] = tap.transform(out, x) if tap.transform else _first_tensor(out)
        return logits, features
