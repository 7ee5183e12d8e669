"""``hidden-at``: adversarial training plus the adversarial hidden loss (An et al. 2024)."""

from __future__ import annotations

import contextlib
import weakref
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from robustseg.defenses.base import Defense, SampleIds
from robustseg.errors import ConfigError
from robustseg.registry import DEFENSES, DISTANCES
from robustseg.validation import check_float, parse_bool

if TYPE_CHECKING:
    from robustseg.attacks.base import Attack

__all__ = ["HiddenAdversarialTraining", "normalize_layers"]

_BASES = ("mixed", "adv")


def normalize_layers(layers: str | Sequence[str] | Mapping[str, float]) -> dict[str, float]:
    """Turn a layer selection into ``{name or glob: weight}``.

    Args:
        layers: a name or glob (``"encoder.stage4"``, ``"encoder.*"``), a list of them (weight
            1 each), or a dict ``{name or glob: weight}`` with weights >= 0.

    Returns:
        The selection as an ordered dict.

    Raises:
        ConfigError: an empty selection, a non-string name, or a negative/non-finite weight.
    """
    if isinstance(layers, str):
        selection = {layers: 1.0}
    elif isinstance(layers, Mapping):
        selection = {}
        for key, weight in layers.items():
            selection[key] = check_float(f"layers[{key!r}]", weight, low=0.0)
    elif isinstance(layers, Sequence):
        selection = {item: 1.0 for item in layers}
    else:
        raise ConfigError(
            f"Expected argument `layers` to be a name, a list of names or a dict "
            f"{{name: weight}}, but got {type(layers).__name__}"
        )
    if not selection:
        raise ConfigError("Expected argument `layers` to select at least one layer, but got none")
    for key in selection:
        if not isinstance(key, str) or not key:
            raise ConfigError(f"Expected layer names to be non-empty strings, but got {key!r}")
    return selection


@DEFENSES.register(
    "hidden-at",
    description="AT plus the adversarial hidden loss on hidden-layer features (An et al. 2024).",
)
class HiddenAdversarialTraining(Defense):
    """Adversarial training with an adversarial hidden loss, the method of An, Sevastopoulos
    and Makedon 2024, "Enhancing Robustness of Indoor Robotic Navigation with Free-Space
    Segmentation Models Against Adversarial Attacks".

    ``L = L_base + lambda * sum_l w_l * D(h_l(x), h_l(x_adv))`` where ``L_base`` is the
    mixed objective ``w CE(f(x), y) + (1-w) CE(f(x_adv), y)`` (``base="mixed"``, the default,
    as in the paper) or ``CE(f(x_adv), y)`` (``base="adv"``); ``h_l`` are the features of the
    selected hidden layers, ``D`` a distance from ``DISTANCES`` and ``x_adv`` comes from the
    training attack (default PGD, L-inf, eps 0.01 in pixel space, 3 steps). The paper finds
    ``lambda <= 1`` helps and ``lambda = 10`` over-smooths.

    Defaults: every encoder stage, ``mse``, ``lambda = 1``, the mixed base and the clean
    features detached (a fixed target): the setting chosen by robustseg's hidden-loss study,
    whose protocol and current numbers are in docs/study-hidden.md (reproduced by
    ``benchmarks/study_hidden.py``).

    Cost: the features are captured by forward hooks in the same two forward passes (clean
    and adversarial) that give the CE terms, through ``model.forward_features``: no extra
    forward pass, so a step costs the same as ``mixed-at`` plus the distance. With
    ``base="adv"`` the clean pass still runs once, because its features are needed (one
    forward pass more than ``at``); if the clean branch is also detached it runs under
    ``torch.no_grad()`` and keeps no graph.

    Args:
        layers: hidden layers: an alias (``"encoder.stage4"``, ``"decoder"``), a raw module
            path, a glob (``"encoder.*"``), a list of those, or a dict ``{layer or glob:
            weight}``. Resolved against the model at the first step (unknown names raise a
            ConfigError listing the model's aliases). When a layer matches several entries,
            the last entry's weight wins. Default ``"encoder.*"`` (every encoder stage,
            weight 1 each).
        distance: a ``DISTANCES`` name (``"mse"``, ``"l1"``, ``"cosine"``, ``"kl"``,
            ``"infonce"``) or a callable ``d(clean_feat, adv_feat) -> scalar``.
        lam: ``lambda >= 0``, the weight of the hidden loss (default 1.0).
        base: ``"mixed"`` or ``"adv"``.
        clean_weight: ``w`` of the mixed objective, in [0, 1] (default 0.5).
        detach_clean: stop gradients through the clean features (they become a fixed
            target; default ``True``, see above). Text is parsed strictly (``"no"`` is
            false, ``"nope"`` an error).
        distance_kwargs: parameters of the distance, e.g. ``{"temperature": 0.5}``.
        attack: the training attack (see :class:`~robustseg.defenses.base.Defense`).
        ignore_index: label of unlabeled pixels.

    Raises:
        ConfigError: ``lam < 0``, an unknown ``base``, bad ``layers`` or weights, or distance
            kwargs given with a callable distance.
        UnknownNameError: an unknown distance name (with suggestions).

    Example:
        >>> from robustseg import DEFENSES
        >>> d = DEFENSES.create("hidden-at", layers={"encoder.stage4": 1.0}, distance="cosine")
        >>> d.params()["distance"]
        {'name': 'cosine', 'over': 'channel', 'eps': 1e-08}
    """

    name = "hidden-at"

    def __init__(
        self,
        *,
        layers: str | Sequence[str] | Mapping[str, float] = "encoder.*",
        distance: str | Callable[[torch.Tensor, torch.Tensor], torch.Tensor] = "mse",
        lam: float = 1.0,
        base: str = "mixed",
        clean_weight: float = 0.5,
        detach_clean: bool = True,
        distance_kwargs: Mapping[str, Any] | None = None,
        attack: Attack | Mapping[str, Any] | str | None = None,
        ignore_index: int = 255,
    ) -> None:
        self.layers = normalize_layers(layers)
        self.lam = check_float("lam", lam, low=0.0)
        if base not in _BASES:
            raise ConfigError(
                f"Expected argument `base` to be one of {', '.join(repr(b) for b in _BASES)}, "
                f"but got {base!r}"
            )
        self.base = base
        self.clean_weight = check_float("clean_weight", clean_weight, low=0.0, high=1.0)
        self.detach_clean = parse_bool("detach_clean", detach_clean)
        kwargs = dict(distance_kwargs or {})
        if isinstance(distance, str):
            self.distance = DISTANCES.create(distance, **kwargs)
        elif callable(distance):
            if kwargs:
                raise ConfigError(
                    "Expected no `distance_kwargs` with a callable `distance`",
                    hint="configure the callable itself",
                )
            self.distance = distance
        else:
            raise ConfigError(
                f"Expected argument `distance` to be a distance name or a callable, but got "
                f"{type(distance).__name__}",
                hint=f"available distances: {', '.join(DISTANCES.list())}",
            )
        super().__init__(attack=attack, ignore_index=ignore_index)
        self._resolved: tuple[weakref.ref[nn.Module], dict[str, float]] | None = None

    def params(self) -> dict[str, Any]:
        """Layers, distance, lambda, base, clean weight, detach flag, ignore index."""
        describe = getattr(self.distance, "describe", None)
        if callable(describe):
            distance: Any = describe()
        else:
            distance = {"callable": getattr(self.distance, "__qualname__", repr(self.distance))}
        return {
            "layers": dict(self.layers),
            "distance": distance,
            "lam": self.lam,
            "base": self.base,
            "clean_weight": self.clean_weight,
            "detach_clean": self.detach_clean,
            **super().params(),
        }

    def resolve(self, model: nn.Module) -> dict[str, float]:
        """The model's layer names selected by ``layers``, with their weights.

        Raises:
            ConfigError: the model has no ``forward_features`` / ``resolve_layers`` (not a
                SegModel), or a name/glob matches none of its layers (the message lists the
                available aliases).
        """
        if self._resolved is not None and self._resolved[0]() is model:
            return self._resolved[1]
        resolver = getattr(model, "resolve_layers", None)
        if not callable(resolver) or not callable(getattr(model, "forward_features", None)):
            raise ConfigError(
                f"Defense 'hidden-at' needs a SegModel with forward_features(), but got "
                f"{type(model).__name__}",
                hint="wrap your module with robustseg.models.wrap_module",
            )
        weights: dict[str, float] = {}
        for pattern, weight in self.layers.items():
            for name in resolver(pattern):
                weights.pop(name, None)
                weights[name] = weight
        self._resolved = (weakref.ref(model), weights)
        return weights

    def check_model(self, model: nn.Module) -> None:
        """Resolve the layers against ``model`` (raises ConfigError for unknown layers)."""
        self.resolve(model)

    def objective(
        self,
        model: nn.Module,
        images: torch.Tensor,
        labels: torch.Tensor,
        adv: torch.Tensor,
        *,
        sample_ids: SampleIds = None,
    ) -> dict[str, torch.Tensor]:
        """The terms ``ce_clean``, ``ce_adv``, ``hidden``, ``hidden/<layer>`` and ``total``.

        ``hidden`` is the weighted sum over layers before multiplying by ``lambda``.
        """
        weights = self.resolve(model)
        names = list(weights)
        forward_features: Any = model.forward_features
        no_clean_graph = self.base == "adv" and self.detach_clean
        with torch.no_grad() if no_clean_graph else contextlib.nullcontext():
            logits_clean, feats_clean = forward_features(images, names)
        logits_adv, feats_adv = forward_features(adv, names)
        ce_clean = self.ce(logits_clean, labels)
        ce_adv = self.ce(logits_adv, labels)
        terms: dict[str, torch.Tensor] = {}
        hidden = ce_adv.new_zeros(())
        for name in names:
            clean = feats_clean[name].detach() if self.detach_clean else feats_clean[name]
            value = torch.as_tensor(self.distance(clean, feats_adv[name]))
            terms[f"hidden/{name}"] = value
            hidden = hidden + weights[name] * value
        if self.base == "mixed":
            base_loss = self.clean_weight * ce_clean + (1.0 - self.clean_weight) * ce_adv
        else:
            base_loss = ce_adv
        total = base_loss + self.lam * hidden
        return {"ce_clean": ce_clean, "ce_adv": ce_adv, "hidden": hidden, **terms, "total": total}
