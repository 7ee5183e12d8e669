"""SegFormer (Xie et al., NeurIPS 2021) from transformers, under the :class:`SegModel` contract.

"SegFormer: Simple and Efficient Design for Semantic Segmentation with Transformers",
https://arxiv.org/abs/2105.15203. The network is transformers'
``SegformerForSemanticSegmentation``: a hierarchical Mix Transformer encoder (MiT-b0 .. b5)
and an all-MLP decoder predicting at 1/4 of the input resolution; the base class upsamples
the logits bilinearly to the input size.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, cast

import torch
from torch import nn

from robustseg.errors import ConfigError, RobustSegError
from robustseg.models._hf_loading import load_pretrained
from robustseg.models.base import IMAGENET_MEAN, IMAGENET_STD, LayerTap, SegModel
from robustseg.registry import MODELS
from robustseg.validation import unknown_choice

__all__ = ["SEGFORMER_VARIANTS", "SegFormer", "segformer_aliases", "segformer_fields"]

logger = logging.getLogger(__name__)

_MIT_COMMON: dict[str, Any] = {
    "num_channels": 3,
    "num_encoder_blocks": 4,
    "sr_ratios": [8, 4, 2, 1],
    "patch_sizes": [7, 3, 3, 3],
    "strides": [4, 2, 2, 2],
    "num_attention_heads": [1, 2, 5, 8],
    "mlp_ratios": [4, 4, 4, 4],
    "hidden_act": "gelu",
    "hidden_dropout_prob": 0.0,
    "attention_probs_dropout_prob": 0.0,
    "classifier_dropout_prob": 0.1,
    "initializer_range": 0.02,
    "drop_path_rate": 0.1,
    "layer_norm_eps": 1e-6,
    "semantic_loss_ignore_index": 255,
    "reshape_last_stage": True,
}

#: ``SegformerConfig`` fields of each variant: b0 .. b5 as published in the ``nvidia/mit-b0``
#: .. ``nvidia/mit-b5`` configs (and transformers' conversion script), plus ``tiny``, a
#: CPU-test-sized network (about 0.1 M parameters) that is not a published model.
_MIT_WIDE = [64, 128, 320, 512]


def _mit(hidden: list[int], depths: list[int], decoder: int, **more: Any) -> dict[str, Any]:
    """The ``SegformerConfig`` fields of one MiT variant."""
    return {
        **_MIT_COMMON,
        "hidden_sizes": hidden,
        "depths": depths,
        "decoder_hidden_size": decoder,
        **more,
    }


SEGFORMER_VARIANTS: dict[str, dict[str, Any]] = {
    "b0": _mit([32, 64, 160, 256], [2, 2, 2, 2], 256),
    "b1": _mit(_MIT_WIDE, [2, 2, 2, 2], 256),
    "b2": _mit(_MIT_WIDE, [3, 4, 6, 3], 768),
    "b3": _mit(_MIT_WIDE, [3, 4, 18, 3], 768),
    "b4": _mit(_MIT_WIDE, [3, 8, 27, 3], 768),
    "b5": _mit(_MIT_WIDE, [3, 6, 40, 3], 768),
    "tiny": _mit(
        [8, 16, 32, 64], [1, 1, 1, 1], 32, num_attention_heads=[1, 1, 2, 2], mlp_ratios=[2, 2, 2, 2]
    ),
}

# Fields a checkpoint's config must agree on with an explicitly requested variant.
_ARCH_FIELDS = ("hidden_sizes", "depths", "decoder_hidden_size")


def stage_sizes(
    height: int, width: int, patch_sizes: Sequence[int], strides: Sequence[int]
) -> list[tuple[int, int]]:
    """Spatial size ``(h, w)`` of every encoder stage for an input of ``height x width``.

    Each stage starts with an overlapping patch embedding, a convolution with kernel ``k``,
    stride ``s`` and padding ``k // 2``: ``h_out = (h + 2 * (k // 2) - k) // s + 1``, which is
    ``ceil(H / 4)`` for the first stage of MiT and ``ceil(h / 2)`` for the others.

    Args:
        height: input height.
        width: input width.
        patch_sizes: the embedding kernel of every stage.
        strides: the embedding stride of every stage.

    Returns:
        One ``(h, w)`` per stage.

    Example:
        >>> stage_sizes(50, 70, [7, 3, 3, 3], [4, 2, 2, 2])
        [(13, 18), (7, 9), (4, 5), (2, 3)]
    """
    sizes = []
    h, w = height, width
    for k, s in zip(patch_sizes, strides, strict=True):
        h = (h + 2 * (k // 2) - k) // s + 1
        w = (w + 2 * (k // 2) - k) // s + 1
        sizes.append((h, w))
    return sizes


class _StageFeature:
    """Hook-output transform: a stage's output as ``[B, C, h, w]``.

    transformers 5 stages already return maps; transformers 4 taps the per-stage layer norm,
    whose output is a token sequence ``[B, h*w, C]`` reshaped here with ``h, w`` computed
    from the input size.
    """

    def __init__(self, stage: int, patch_sizes: Sequence[int], strides: Sequence[int]) -> None:
        self.stage = stage
        self.patch_sizes = list(patch_sizes)
        self.strides = list(strides)

    def __call__(self, output: Any, x: torch.Tensor) -> torch.Tensor:
        feature = output[0] if isinstance(output, (tuple, list)) else output
        if not isinstance(feature, torch.Tensor):
            raise RobustSegError(
                f"SegFormer stage {self.stage + 1} returned {type(feature).__name__}, not a tensor"
            )
        if feature.ndim == 4:
            return feature
        h, w = stage_sizes(x.shape[-2], x.shape[-1], self.patch_sizes, self.strides)[self.stage]
        batch, tokens, channels = feature.shape
        if tokens != h * w:
            raise RobustSegError(
                f"SegFormer stage {self.stage + 1} has {tokens} tokens, expected {h}x{w} "
                f"for an input of {x.shape[-2]}x{x.shape[-1]}"
            )
        return feature.reshape(batch, h, w, channels).permute(0, 3, 1, 2)


def _config_fields() -> set[str]:
    from transformers import SegformerConfig

    return set(SegformerConfig().to_dict())


def _check_overrides(config: Mapping[str, Any] | None) -> dict[str, Any]:
    overrides = dict(config or {})
    for key in ("num_labels", "id2label", "label2id"):
        if key in overrides:
            raise ConfigError(f"Set `num_classes` instead of `config['{key}']`")
    unknown = sorted(set(overrides) - _config_fields()) if overrides else []
    if unknown:
        raise ConfigError(
            f"Unknown SegformerConfig field `{unknown[0]}` in argument `config`",
            hint=f"fields: {', '.join(sorted(_config_fields()))}",
        )
    return overrides


def _build_random(fields: Mapping[str, Any], num_classes: int) -> nn.Module:
    from transformers import SegformerConfig, SegformerForSemanticSegmentation

    try:
        hf_config = SegformerConfig(**{**fields, "num_labels": num_classes})
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"Invalid SegFormer config in argument `config`: {exc}") from exc
    return SegformerForSemanticSegmentation(hf_config)


@MODELS.register(
    "segformer",
    description="SegFormer (Xie et al. 2021) via transformers; variants b0..b5 and tiny.",
)
class SegFormer(SegModel):
    """SegFormer with a MiT encoder, transformers' ``SegformerForSemanticSegmentation``.

    Paper: Xie et al., "SegFormer: Simple and Efficient Design for Semantic Segmentation with
    Transformers", NeurIPS 2021. Inputs are normalised with the ImageNet mean/std (as
    transformers' SegFormer image processor does); logits come at 1/4 resolution and are
    upsampled bilinearly to the input size by :class:`SegModel`. Any input size works.

    Layer aliases:

    - ``encoder.stage1`` .. ``encoder.stage4``: the output of each encoder stage after its
      final layer norm, ``[B, hidden_sizes[i], h_i, w_i]`` with ``h_1 = ceil(H / 4)`` and
      ``h_{i+1} = ceil(h_i / 2)`` (the ``hidden_states`` transformers returns).
    - ``decoder``: the fused decoder feature, after ``linear_fuse``, batch norm and ReLU and
      before dropout and the classifier, ``[B, decoder_hidden_size, ceil(H/4), ceil(W/4)]``.

    The transformers network is ``self.net``; its own module paths (``net.decode_head...``)
    work as layer names too.

    Args:
        num_classes: number of output classes (the decode head's classifier is sized to it).
        variant: ``"b0"`` .. ``"b5"`` (the published MiT configs) or ``"tiny"`` (for tests).
            Defaults to ``"b0"``; with ``pretrained`` the checkpoint's config is used and an
            explicit variant must agree with it.
        pretrained: ``None`` for random initialisation, a Hugging Face hub id (e.g.
            ``"nvidia/mit-b0"``, needs network access) or a local directory written by
            ``save_pretrained``. Loaded with transformers' ``from_pretrained(...,
            num_labels=num_classes, ignore_mismatched_sizes=True)``: a head of another size is
            replaced by a freshly initialised one.
        config: extra ``SegformerConfig`` fields overriding the variant's (for example
            ``{"drop_path_rate": 0.0}``).

    Raises:
        ConfigError: unknown variant (with suggestions), bad ``num_classes`` or config field,
            or a variant that contradicts the checkpoint.
        CheckpointError: ``pretrained`` is a missing directory, has no config, or the hub id
            cannot be loaded (e.g. offline).

    Example:
        >>> import torch
        >>> model = SegFormer(num_classes=2, variant="tiny")
        >>> model(torch.rand(1, 3, 50, 70)).shape
        torch.Size([1, 2, 50, 70])
    """

    tiny_kwargs: ClassVar[dict[str, Any]] = {"variant": "tiny"}

    def __init__(
        self,
        num_classes: int,
        variant: str | None = None,
        *,
        pretrained: str | os.PathLike[str] | None = None,
        config: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(num_classes, mean=IMAGENET_MEAN, std=IMAGENET_STD)
        if variant is not None and (
            not isinstance(variant, str) or variant.lower() not in SEGFORMER_VARIANTS
        ):
            raise unknown_choice("SegFormer variant", str(variant), list(SEGFORMER_VARIANTS))
        overrides = _check_overrides(config)
        self.variant = variant.lower() if variant is not None else None
        if pretrained is not None:
            if not isinstance(pretrained, (str, os.PathLike)) or not str(pretrained):
                raise ConfigError(
                    "Expected argument `pretrained` to be None, a hub id or a directory, "
                    f"but got {pretrained!r}"
                )
            loaded = load_pretrained(
                os.fspath(pretrained), num_classes=num_classes, overrides=overrides
            )
            self.net, self.replaced_head = loaded.net, loaded.replaced_head
            if self.variant is not None:
                self._check_variant(os.fspath(pretrained))
            # from_pretrained returns eval mode; keep the nn.Module convention (train mode)
            # and float32 like the randomly initialised models.
            self.net.float()
        else:
            fields = {**SEGFORMER_VARIANTS[self.variant or "b0"], **overrides}
            self.net = _build_random(fields, num_classes)
        self.net.train(self.training)
        hf_cfg = self.hf_config
        self._aliases = segformer_aliases(self.net, hf_cfg)

    def _check_variant(self, pretrained: str) -> None:
        expected = SEGFORMER_VARIANTS[self.variant or "b0"]
        got = self.hf_config
        diff = [f for f in _ARCH_FIELDS if _as_list(getattr(got, f)) != _as_list(expected[f])]
        if diff:
            field = diff[0]
            raise ConfigError(
                f"Expected the checkpoint `pretrained`='{pretrained}' to be SegFormer-"
                f"{self.variant} ({field}={expected[field]}), but its config has "
                f"{field}={getattr(got, field)}",
                hint="leave `variant` out to use the checkpoint's own configuration",
            )

    def architecture(self) -> dict[str, Any]:
        """Arguments that rebuild this network without ``pretrained``: its full config.

        A checkpoint records them, so a model made from a directory or hub id is rebuilt
        from the checkpoint alone (the directory may be gone, nothing is downloaded).
        """
        return {"variant": None, "pretrained": None, "config": segformer_fields(self.hf_config)}

    @property
    def hf_config(self) -> Any:
        """The transformers ``SegformerConfig`` of the network."""
        return cast(Any, self.net).config

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, C, ceil(H/4), ceil(W/4)]`` of normalised images.

        Raises:
            ConfigError: images too small for the network (naming the smallest size).
        """
        self._check_size(int(x_normalized.shape[-2]), int(x_normalized.shape[-1]))
        output = self.net(pixel_values=x_normalized, return_dict=True)
        logits: torch.Tensor = output.logits
        return logits

    def _check_size(self, height: int, width: int) -> None:
        """Refuse images on which a stage's spatial-reduction attention (a ``sr_ratio`` x
        ``sr_ratio`` convolution of the stage's feature map) would not fit."""
        if self._fits(height, width):
            return
        side = next(n for n in range(1, 1 << 16) if self._fits(n, n))
        raise ConfigError(
            f"Expected images of at least {side}x{side} pixels for SegFormer (its attention "
            f"reduces the stages by {list(self.hf_config.sr_ratios)}), but got "
            f"{height}x{width}",
            hint=f"use an image size of {side} or more",
        )

    def _fits(self, height: int, width: int) -> bool:
        cfg = self.hf_config
        stages = stage_sizes(height, width, list(cfg.patch_sizes), list(cfg.strides))
        return all(min(h, w) >= r for (h, w), r in zip(stages, cfg.sr_ratios, strict=True))

    def layer_aliases(self) -> dict[str, LayerTap]:
        """``encoder.stage1`` .. ``encoder.stage4`` and ``decoder`` (see the class docstring)."""
        return dict(self._aliases)


def segformer_fields(hf_config: Any) -> dict[str, Any]:
    """The architecture fields of a ``SegformerConfig`` (those the variants set), as JSON."""
    return {key: _plain(getattr(hf_config, key)) for key in SEGFORMER_VARIANTS["b0"]}


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def segformer_aliases(net: nn.Module, hf_config: Any, prefix: str = "net") -> dict[str, LayerTap]:
    """The layer aliases of a transformers SegFormer ``net`` held as attribute ``prefix``.

    Args:
        net: a ``SegformerForSemanticSegmentation``.
        hf_config: its config.
        prefix: the attribute path of ``net`` inside the :class:`SegModel`.

    Returns:
        ``encoder.stage1`` .. ``encoder.stageN`` and ``decoder`` (see :class:`SegFormer`).

    Raises:
        ConfigError: ``reshape_last_stage`` is False.
        RobustSegError: the stages are not found in this transformers version.
    """
    if not getattr(hf_config, "reshape_last_stage", True):
        raise ConfigError(
            "Expected SegFormer `reshape_last_stage` to be True, but got False",
            hint="robustseg needs every stage output as a [B, C, h, w] map",
        )
    blocks = int(hf_config.num_encoder_blocks)
    modules = dict(net.named_modules())
    if "segformer.stages.0" in modules:  # transformers >= 5: stages return [B, C, h, w]
        paths = [f"{prefix}.segformer.stages.{i}" for i in range(blocks)]
    elif "segformer.encoder.layer_norm.0" in modules:  # transformers 4: [B, N, C] tokens
        paths = [f"{prefix}.segformer.encoder.layer_norm.{i}" for i in range(blocks)]
    else:
        raise RobustSegError(
            "Cannot find the SegFormer encoder stages in this transformers version",
            hint="please report the installed transformers version",
        )
    patch_sizes, strides = list(hf_config.patch_sizes), list(hf_config.strides)
    aliases = {
        f"encoder.stage{i + 1}": LayerTap(path, _StageFeature(i, patch_sizes, strides))
        for i, path in enumerate(paths)
    }
    aliases["decoder"] = LayerTap(f"{prefix}.decode_head.activation")
    return aliases


def _as_list(value: Any) -> list[Any]:
    return list(value) if isinstance(value, (list, tuple)) else [value]
