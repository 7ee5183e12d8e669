"""Any transformers ``AutoModelForSemanticSegmentation`` under the :class:`SegModel` contract.

The ``transformers`` entry loads a directory written by ``save_pretrained`` or a hub id
(SegFormer, BEiT, DPT, MobileViT, UperNet, ...: any model whose output has dense ``logits``),
reads the normalisation from the directory's ``preprocessor_config.json`` and can map the
model's own classes onto the dataset's (:class:`~robustseg.models.class_map.ClassMap`).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, cast

import torch
from torch import nn

from robustseg.errors import ConfigError
from robustseg.models._hf_loading import load_pretrained, read_preprocessor
from robustseg.models._outputs import check_dense_logits
from robustseg.models.base import IMAGENET_MEAN, IMAGENET_STD, LayerTap, SegModel
from robustseg.models.class_map import ClassMap
from robustseg.models.segformer import SEGFORMER_VARIANTS, segformer_aliases
from robustseg.models.wrap import check_layer_aliases
from robustseg.registry import MODELS
from robustseg.validation import check_positive_int

__all__ = ["TransformersModel", "preprocessor_normalization"]

# Config entries that describe where a config came from, not the architecture.
_PROVENANCE = ("_name_or_path", "transformers_version", "architectures", "model_type")


def preprocessor_normalization(
    pre: Mapping[str, Any],
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Pixel-space ``(mean, std)`` equivalent to a transformers image processor's steps.

    The processor turns 8-bit pixels ``p`` into ``(p * r - image_mean) / image_std`` with
    ``r = rescale_factor`` when ``do_rescale`` (default 1/255), else 1, and without the
    division when ``do_normalize`` is false. For robustseg's pixels ``x = p / 255`` in [0, 1]
    that is ``(x - mean) / std`` with ``mean = image_mean / (255 r)`` and
    ``std = image_std / (255 r)``.

    Args:
        pre: the ``preprocessor_config.json`` contents.

    Returns:
        ``(mean, std)``, three values each.

    Raises:
        ConfigError: a mean/std that is not three numbers (one number is repeated), or a
            non-positive std or rescale factor.

    Example:
        >>> preprocessor_normalization({"image_mean": [0.5, 0.5, 0.5], "image_std": [0.5] * 3})
        ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5))
    """
    rescale = float(pre.get("rescale_factor", 1 / 255)) if pre.get("do_rescale", True) else 1.0
    scale = 255.0 * rescale
    if pre.get("do_normalize", True):
        mean = _three(pre.get("image_mean", IMAGENET_MEAN), "image_mean")
        std = _three(pre.get("image_std", IMAGENET_STD), "image_std")
    else:
        mean, std = (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)
    if scale <= 0 or any(s <= 0 for s in std):
        raise ConfigError(
            f"Expected a positive `rescale_factor` and `image_std` in the preprocessor config, "
            f"but got {pre.get('rescale_factor')} and {list(std)}"
        )
    return tuple(m / scale for m in mean), tuple(s / scale for s in std)


def _three(value: Any, name: str) -> tuple[float, ...]:
    values = [value] * 3 if isinstance(value, (int, float)) else value
    if not isinstance(values, (list, tuple)) or len(values) != 3:
        raise ConfigError(
            f"Expected the preprocessor config's `{name}` to be 3 numbers, but got {value!r}"
        )
    return tuple(float(v) for v in values)


def _from_config(config: Mapping[str, Any], num_classes: int | None) -> nn.Module:
    from transformers import AutoConfig, AutoModelForSemanticSegmentation

    if not isinstance(config, Mapping) or not isinstance(config.get("model_type"), str):
        raise ConfigError(
            "Expected argument `config` to be a transformers config dict with a `model_type` "
            f"(as config.to_dict() gives), but got {config!r:.200}"
        )
    fields = {k: v for k, v in config.items() if k not in _PROVENANCE}
    if num_classes is not None:
        fields = {k: v for k, v in fields.items() if k not in ("id2label", "label2id")}
        fields["num_labels"] = num_classes
    elif isinstance(fields.get("id2label"), Mapping):
        fields["id2label"] = {int(k): v for k, v in fields["id2label"].items()}
        fields.pop("label2id", None)
    try:
        hf_config = AutoConfig.for_model(config["model_type"], **fields)
        return cast(nn.Module, AutoModelForSemanticSegmentation.from_config(hf_config))
    except (TypeError, ValueError, KeyError) as exc:
        raise ConfigError(
            f"Cannot build a transformers segmentation model from argument `config` "
            f"(model_type '{config['model_type']}'): {type(exc).__name__}: {exc}"
        ) from exc


def _model_classes(hf_config: Any) -> list[str]:
    labels = getattr(hf_config, "id2label", None) or {}
    count = int(getattr(hf_config, "num_labels", len(labels)))
    return [str(labels.get(i, labels.get(str(i), i))) for i in range(count)]


def _normalization(
    source: str | None, mean: Sequence[float] | None, std: Sequence[float] | None
) -> tuple[Sequence[float], Sequence[float]]:
    if (mean is None) != (std is None):
        raise ConfigError("Expected arguments `mean` and `std` to be given together, or neither")
    if mean is not None and std is not None:
        return mean, std
    pre = read_preprocessor(source) if source is not None else None
    if pre is not None:
        return preprocessor_normalization(pre)
    if source is not None:
        raise ConfigError(
            f"The transformers model `source`='{source}' has no preprocessor_config.json, so "
            "its input normalisation is unknown",
            hint="give mean= and std= in pixel space [0, 1] (ImageNet's are "
            f"{list(IMAGENET_MEAN)} and {list(IMAGENET_STD)}), or save the image processor "
            "next to the model (processor.save_pretrained(directory))",
        )
    return IMAGENET_MEAN, IMAGENET_STD


@MODELS.register(
    "transformers",
    description="Any transformers AutoModelForSemanticSegmentation (directory or hub id).",
)
class TransformersModel(SegModel):
    """A transformers semantic-segmentation model from a directory, a hub id or a config.

    The network (``self.net``) is loaded with ``AutoModelForSemanticSegmentation
    .from_pretrained`` (safetensors, or a ``.bin`` read with ``weights_only``) and called as
    ``net(pixel_values=x)``; its output's ``logits`` must be dense ``[B, C, h, w]`` at any
    resolution (upsampled bilinearly to the input size).

    Normalisation, in this order: ``mean``/``std`` when given (pixel space [0, 1]); else the
    ``preprocessor_config.json`` of ``source`` (``image_mean``, ``image_std``,
    ``do_normalize``, ``do_rescale``, ``rescale_factor``, see
    :func:`preprocessor_normalization`); else, for a ``source`` without one, a ConfigError;
    a model built from ``config`` alone uses ImageNet's.

    Classes: without ``class_map`` the head gets ``num_classes`` outputs (a head of another
    size is replaced by a freshly initialised one, for fine-tuning); with ``class_map`` the
    model keeps its own head and each dataset class is the logsumexp of the model classes
    mapped to it (see :class:`~robustseg.models.class_map.ClassMap`).

    Layer aliases: ``encoder.stage1`` .. ``encoder.stage4`` and ``decoder`` for SegFormer
    models (as :class:`~robustseg.models.SegFormer`); for others the ``layer_aliases`` given
    (alias -> module path in ``net.named_modules()``).

    Args:
        num_classes: the dataset's number of classes.
        source: a ``save_pretrained`` directory or a hub id.
        config: instead of ``source``, a transformers config dict with ``model_type`` (as
            ``config.to_dict()`` gives): a randomly initialised model of that architecture.
            Checkpoints record this, so they rebuild without ``source``.
        mean: per-channel normalisation mean in pixel space.
        std: per-channel normalisation standard deviation in pixel space.
        class_map: model classes of each dataset class, by name (``id2label``) or index;
            ``"*"`` for every other class, e.g. ``["*", ["floor", "road"]]``.
        layer_aliases: alias -> module path inside the network.

    Raises:
        ConfigError: neither or both of ``source`` and ``config``, a bad normalisation, a
            class map naming classes the model lacks (the message lists them), a head size
            that does not match, or (at a forward) an output without dense logits.
        CheckpointError: a missing directory, one without config or weights, a pickle that
            needs code to load, or a hub id that cannot be loaded (e.g. offline).

    Example:
        >>> import torch
        >>> from robustseg import MODELS
        >>> tiny = TransformersModel.tiny_kwargs
        >>> model = MODELS.create("transformers", num_classes=2, **tiny)
        >>> model(torch.rand(1, 3, 32, 32)).shape
        torch.Size([1, 2, 32, 32])
    """

    tiny_kwargs: ClassVar[dict[str, Any]] = {
        "config": {"model_type": "segformer", **SEGFORMER_VARIANTS["tiny"]}
    }

    def __init__(
        self,
        num_classes: int,
        source: str | None = None,
        *,
        config: Mapping[str, Any] | None = None,
        mean: Sequence[float] | None = None,
        std: Sequence[float] | None = None,
        class_map: Any = None,
        layer_aliases: Mapping[str, str] | None = None,
    ) -> None:
        if (source is None) == (config is None):
            raise ConfigError(
                "Expected exactly one of the arguments `source` (a directory or hub id) and "
                f"`config` (a transformers config dict), but got source={source!r} and "
                f"config={'given' if config is not None else None}"
            )
        if source is not None and (not isinstance(source, (str, os.PathLike)) or not str(source)):
            raise ConfigError(
                f"Expected argument `source` to be a directory or hub id, but got {source!r}"
            )
        source = os.fspath(source) if source is not None else None
        head = None if class_map is not None else check_positive_int(num_classes, "num_classes")
        replaced: tuple[str, ...] = ()
        if source is not None:
            loaded = load_pretrained(source, num_classes=head, auto=True, argument="source")
            net, replaced = loaded.net, loaded.replaced_head
        else:
            net = _from_config(config or {}, head)
        norm = _normalization(source, mean, std)
        super().__init__(num_classes, mean=norm[0], std=norm[1])
        self.net = net.train(self.training)
        self.replaced_head = replaced
        self.source = source
        self.class_map = class_map
        self.classes = (
            ClassMap(class_map, num_classes, _model_classes(self.hf_config))
            if class_map is not None
            else None
        )
        self._check_head()
        if getattr(self.hf_config, "model_type", None) == "segformer":
            self._aliases = segformer_aliases(self.net, self.hf_config)
        else:
            self._aliases = {}
        self._aliases.update(check_layer_aliases(self.net, layer_aliases or {}))

    def _check_head(self) -> None:
        labels = int(getattr(self.hf_config, "num_labels", self.num_classes))
        if self.classes is None and labels != self.num_classes:
            raise ConfigError(
                f"Expected the transformers model to have `num_classes`={self.num_classes} "
                f"outputs, but its config has num_labels={labels}",
                hint="give class_map= to map the model's classes onto the dataset's",
            )

    @property
    def hf_config(self) -> Any:
        """The transformers config of the network."""
        return cast(Any, self.net).config

    def architecture(self) -> dict[str, Any]:
        """Arguments that rebuild the network without ``source``: config and normalisation."""
        config = {k: v for k, v in self.hf_config.to_dict().items() if k != "_name_or_path"}
        return {
            "source": None,
            "config": config,
            "mean": self.mean.flatten().tolist(),
            "std": self.std.flatten().tolist(),
        }

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        """Dataset-class logits ``[B, C, h, w]`` of normalised images.

        Raises:
            ConfigError: the network's output holds no dense logits.
        """
        output = self.net(pixel_values=x_normalized, return_dict=True)
        logits = getattr(output, "logits", None)
        if logits is None and isinstance(output, Mapping):
            logits = output.get("logits")
        logits = check_dense_logits(
            logits, x_normalized.shape[0], what="the transformers model", returned=output
        )
        return self.classes(logits) if self.classes is not None else logits

    def layer_aliases(self) -> dict[str, LayerTap]:
        """SegFormer's stage and decoder aliases, plus any ``layer_aliases`` given."""
        return dict(self._aliases)
