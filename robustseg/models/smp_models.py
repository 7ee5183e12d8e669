"""segmentation-models-pytorch (smp) architectures under the :class:`SegModel` contract.

:class:`SMPModel` wraps any smp architecture by name (``"Unet"``, ``"FPN"``,
``"DeepLabV3"``, ``"Segformer"``, ...); :class:`DeepLabV3` (Chen et al. 2017,
https://arxiv.org/abs/1706.05587) and :class:`PSPNet` (Zhao et al. 2017,
https://arxiv.org/abs/1612.01105) are the two CNN baselines of the robustseg paper.
Encoders are randomly initialised unless ``encoder_weights`` names smp weights (which
downloads them).
"""

from __future__ import annotations

import inspect
import logging
import os
from collections.abc import Sequence
from functools import partial
from typing import Any, ClassVar

import torch
import torch.nn.functional as F

from robustseg.errors import CheckpointError, ConfigError
from robustseg.models._weights import load_weights
from robustseg.models.base import IMAGENET_MEAN, IMAGENET_STD, LayerTap, SegModel
from robustseg.registry import MODELS
from robustseg.validation import check_positive_int, close_names, unknown_choice

__all__ = ["DEFAULT_ENCODER", "DeepLabV3", "PSPNet", "SMPModel", "smp_architectures"]

logger = logging.getLogger(__name__)

#: The default encoder: torchvision's ResNet-18 layout, the smallest ResNet, dilatable for
#: DeepLabV3 and fast on CPU (11 M parameters at full depth).
DEFAULT_ENCODER = "resnet18"

# Arguments robustseg sets itself; users must not pass them through.
_RESERVED = {
    "classes": "num_classes",
    "in_channels": None,
    "activation": None,
}
_PAD_MODES = ("reflect", "replicate", "constant")


def smp_architectures() -> dict[str, type]:
    """smp's architectures by class name (``{"Unet": smp.Unet, ...}``)."""
    import segmentation_models_pytorch as smp

    return {cls.__name__: cls for cls in smp.MODEL_ARCHITECTURES_MAPPING.values()}


def _check_encoder(name: object) -> str:
    if not isinstance(name, str) or not name:
        raise ConfigError(f"Expected argument `encoder_name` to be a str, but got {name!r}")
    from segmentation_models_pytorch.encoders import get_encoder_names

    names = get_encoder_names()
    if name in names:
        return name
    if name.startswith("tu-"):
        import timm

        if timm.is_model(name[3:]):
            return name
        close = close_names(name[3:], timm.list_models(), n=5, cutoff=0.5)
        raise ConfigError(
            f"Unknown timm encoder `encoder_name`='{name}'",
            hint=f"close timm names: {', '.join('tu-' + c for c in close)}"
            if close
            else "see timm.list_models() for the names after 'tu-'",
        )
    close = close_names(name, names, n=5, cutoff=0.5)
    more = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    raise ConfigError(
        f"Unknown smp encoder `encoder_name`='{name}'.{more}",
        hint=f"smp encoders include {', '.join(names[:8])}, ...; any timm model works as "
        "'tu-<timm name>'",
    )


def _check_weights_path(weights: object) -> str:
    if not isinstance(weights, (str, os.PathLike)) or not str(weights):
        raise ConfigError(
            f"Expected argument `weights` to be None or a weights file path, but got {weights!r}"
        )
    return os.fspath(weights)


def _pick(output: Any, _x: torch.Tensor, *, index: int) -> torch.Tensor:
    feature: torch.Tensor = output[index]
    return feature


@MODELS.register(
    "smp",
    description="Any segmentation-models-pytorch architecture by name (arch='Unet', 'FPN', ...).",
)
class SMPModel(SegModel):
    """A segmentation-models-pytorch architecture chosen by name.

    The smp network is ``self.net``. Inputs are normalised with the ImageNet mean/std by
    default (smp's encoders are ImageNet-trained). Architectures that need the input size
    divisible by the encoder's output stride (DeepLabV3, PSPNet, ...) get the normalised
    input padded to the next multiple inside :meth:`predict` and the logits cropped back, so
    any ``H, W >= 32`` works; hidden features then come from the padded image.

    Layer aliases: ``encoder.stage1`` .. ``encoder.stageN`` are the encoder's feature maps
    (smp's encoder returns a list; the identity feature 0 and empty placeholder features
    are skipped, so stage ``i`` has stride ``2**i`` for ResNets unless dilated);
    ``decoder`` is the output of smp's ``decoder`` module, before the segmentation head.

    Args:
        num_classes: number of output classes.
        arch: smp architecture name, case-insensitive (see :func:`smp_architectures`).
        encoder_name: an smp encoder (``"resnet18"``, ``"mobilenet_v2"``, ...) or a timm model
            as ``"tu-<name>"``.
        encoder_weights: ``None`` for random initialisation (default, offline), or smp's
            weights name (e.g. ``"imagenet"``, downloads).
        encoder_depth: number of encoder stages; ``None`` keeps the architecture's default.
        weights: a weights file for the whole network (``state_dict`` of the same smp
            architecture): ``.safetensors``, or a torch file read with
            ``torch.load(weights_only=True)`` (a pickle that needs code to load is refused).
            A Lightning ``{"state_dict": ...}`` wrapper and the key prefixes ``model.``,
            ``module.`` and ``net.`` are accepted; keys that do not fit are named.
        pad_mode: how inputs are padded to the output stride: ``"reflect"`` (default; falls
            back to ``"replicate"`` for inputs smaller than the padding), ``"replicate"`` or
            ``"constant"`` (zeros in normalised space, i.e. the mean colour).
        mean: per-channel normalisation mean in [0, 1] pixel space.
        std: per-channel normalisation standard deviation.
        **arch_kwargs: further arguments of the smp architecture (e.g. ``decoder_channels``),
            checked against its signature.

    Raises:
        ConfigError: unknown architecture, encoder or argument (with suggestions), bad
            ``num_classes``/``encoder_depth``, or an smp construction error.
        CheckpointError: ``encoder_weights`` could not be loaded (e.g. offline), or the
            ``weights`` file is missing, refused or does not fit.

    Example:
        >>> import torch
        >>> model = SMPModel(2, "Unet", encoder_depth=3, decoder_channels=(32, 16, 8))
        >>> model(torch.rand(1, 3, 50, 70)).shape
        torch.Size([1, 2, 50, 70])
    """

    tiny_kwargs: ClassVar[dict[str, Any]] = {
        "arch": "Unet",
        "encoder_name": DEFAULT_ENCODER,
        "encoder_depth": 3,
        "decoder_channels": (32, 16, 8),
    }

    def __init__(
        self,
        num_classes: int,
        arch: str = "Unet",
        *,
        encoder_name: str = DEFAULT_ENCODER,
        encoder_weights: str | None = None,
        encoder_depth: int | None = None,
        weights: str | None = None,
        pad_mode: str = "reflect",
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        **arch_kwargs: Any,
    ) -> None:
        super().__init__(num_classes, mean=mean, std=std)
        architectures = smp_architectures()
        by_lower = {name.lower(): name for name in architectures}
        if not isinstance(arch, str) or arch.lower() not in by_lower:
            raise unknown_choice("smp architecture", str(arch), sorted(architectures))
        self.arch = by_lower[arch.lower()]
        cls = architectures[self.arch]
        self.encoder_name = _check_encoder(encoder_name)
        if pad_mode not in _PAD_MODES:
            raise unknown_choice("`pad_mode`", str(pad_mode), list(_PAD_MODES))
        self.pad_mode = pad_mode

        kwargs = self._check_arch_kwargs(cls, arch_kwargs, encoder_depth)
        if encoder_depth is not None:
            kwargs["encoder_depth"] = check_positive_int(encoder_depth, "encoder_depth", high=5)
        if encoder_weights is not None and not isinstance(encoder_weights, (str, bool)):
            raise ConfigError(
                f"Expected argument `encoder_weights` to be None or a str, but got "
                f"{encoder_weights!r}"
            )
        self.net = self._build(cls, num_classes, encoder_weights, kwargs)
        self.encoder_weights = encoder_weights
        if weights is not None:
            load_weights(self.net, _check_weights_path(weights), what="weights")
        self._stages = [
            i for i, channels in enumerate(self.net.encoder.out_channels) if i >= 1 and channels > 0
        ]
        stride = getattr(self.net.encoder, "output_stride", 32)
        self.output_stride = int(stride) if isinstance(stride, int) else 32
        self.needs_padding = bool(getattr(self.net, "requires_divisible_input_shape", True))

    def _build(
        self, cls: type, num_classes: int, encoder_weights: str | None, kwargs: dict[str, Any]
    ) -> Any:
        try:
            return cls(
                encoder_name=self.encoder_name,
                encoder_weights=encoder_weights,
                in_channels=3,
                classes=num_classes,
                **kwargs,
            )
        except (OSError, ConnectionError) as exc:
            which = (
                f"`encoder_weights`='{encoder_weights}' for `encoder_name`='{self.encoder_name}'"
            )
            hint = "smp downloads encoder weights from the hub; use encoder_weights=None offline"
            message = f"Could not load encoder weights {which}: {type(exc).__name__}: {exc}"
            raise CheckpointError(message, hint=hint) from exc
        except (ValueError, KeyError, TypeError, RuntimeError, AssertionError, IndexError) as exc:
            message = str(exc.args[0]) if exc.args else str(exc)
            raise ConfigError(
                f"Could not build smp.{self.arch} with encoder '{self.encoder_name}' and "
                f"arguments {kwargs}: {type(exc).__name__}: {message}"
            ) from exc

    def _check_arch_kwargs(
        self, cls: type, arch_kwargs: dict[str, Any], encoder_depth: int | None
    ) -> dict[str, Any]:
        params = inspect.signature(cls).parameters
        accepted = [
            name
            for name, p in params.items()
            if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
        ]
        for key in arch_kwargs:
            if key in _RESERVED:
                instead = _RESERVED[key]
                raise ConfigError(
                    f"Argument `{key}` is set by robustseg for smp.{self.arch}",
                    hint=f"use `{instead}` instead"
                    if instead
                    else "robustseg models take RGB images and return raw logits",
                )
        if encoder_depth is not None and "encoder_depth" not in accepted:
            raise ConfigError(f"smp.{self.arch} does not take argument `encoder_depth`")
        # timm ('tu-') encoders take extra keyword arguments; smp's own encoders ignore them.
        if self.encoder_name.startswith("tu-"):
            return dict(arch_kwargs)
        for key in arch_kwargs:
            if key not in accepted:
                close = close_names(key, accepted, n=1)
                more = f" Did you mean `{close[0]}`?" if close else ""
                raise ConfigError(
                    f"Unknown argument `{key}` for smp.{self.arch}.{more}",
                    hint=f"accepted: {', '.join(a for a in accepted if a not in _RESERVED)}",
                )
        return dict(arch_kwargs)

    def architecture(self) -> dict[str, Any]:
        """Arguments that rebuild this network without files: no weights file, no download."""
        return {"weights": None, "encoder_weights": None}

    @property
    def encoder_depth(self) -> int:
        """The number of encoder stages (``len(layer_aliases()) - 1``)."""
        return len(self._stages)

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        """Logits of normalised images, at the input resolution."""
        height, width = x_normalized.shape[-2:]
        pad_h = (-height) % self.output_stride if self.needs_padding else 0
        pad_w = (-width) % self.output_stride if self.needs_padding else 0
        x = x_normalized
        if pad_h or pad_w:
            mode = self.pad_mode
            if mode == "reflect" and (pad_h >= height or pad_w >= width):
                mode = "replicate"
            x = F.pad(x, (0, pad_w, 0, pad_h), mode=mode)
        output = self.net(x)
        logits: torch.Tensor = output[0] if isinstance(output, (tuple, list)) else output
        if pad_h or pad_w:
            padded = (height + pad_h, width + pad_w)
            if tuple(logits.shape[-2:]) != padded:
                logits = F.interpolate(logits, size=padded, mode="bilinear", align_corners=False)
            logits = logits[..., :height, :width]
        return logits

    def layer_aliases(self) -> dict[str, LayerTap]:
        """``encoder.stage1`` .. ``encoder.stageN`` and ``decoder`` (see the class docstring)."""
        aliases = {
            f"encoder.stage{k + 1}": LayerTap("net.encoder", partial(_pick, index=index))
            for k, index in enumerate(self._stages)
        }
        aliases["decoder"] = LayerTap("net.decoder")
        return aliases


_TINY_ENCODER: dict[str, Any] = {"encoder_name": DEFAULT_ENCODER, "encoder_depth": 3}


@MODELS.register(
    "deeplabv3",
    description="DeepLabV3 (Chen et al. 2017) via segmentation-models-pytorch.",
)
class DeepLabV3(SMPModel):
    """DeepLabV3 (Chen et al. 2017, "Rethinking Atrous Convolution") from smp.

    A dilated encoder (output stride ``encoder_output_stride``) and an ASPP decoder; see
    :class:`SMPModel` for padding, normalisation and the layer aliases (``decoder`` is the
    ASPP module's output, ``[B, decoder_channels, H/8, W/8]`` by default).

    Args:
        num_classes: number of output classes.
        encoder_output_stride: 8 (default, as in smp) or 16.
        decoder_channels: ASPP channels (default 256).
        encoder_depth: encoder stages, 3 to 5 (default 5).
        encoder_name: smp encoder name (default ``"resnet18"``), as for :class:`SMPModel`.
        encoder_weights: ``None`` (random, default) or smp weights name (downloads).
        pad_mode: see :class:`SMPModel`.
        **arch_kwargs: further ``smp.DeepLabV3`` arguments.

    Raises:
        ConfigError: an output stride other than 8 or 16, a depth outside 3..5, and the
            errors of :class:`SMPModel`.
        CheckpointError: as for :class:`SMPModel`.
    """

    tiny_kwargs: ClassVar[dict[str, Any]] = {**_TINY_ENCODER, "decoder_channels": 16}

    def __init__(
        self,
        num_classes: int,
        *,
        encoder_output_stride: int = 8,
        decoder_channels: int = 256,
        encoder_depth: int = 5,
        encoder_name: str = DEFAULT_ENCODER,
        encoder_weights: str | None = None,
        pad_mode: str = "reflect",
        **arch_kwargs: Any,
    ) -> None:
        check_positive_int(encoder_depth, "encoder_depth", low=3, high=5)
        if encoder_output_stride not in (8, 16) or isinstance(encoder_output_stride, bool):
            raise ConfigError(
                "Expected argument `encoder_output_stride` to be 8 or 16, but got "
                f"{encoder_output_stride!r}"
            )
        arch_kwargs["decoder_channels"] = check_positive_int(decoder_channels, "decoder_channels")
        encoder = {"encoder_name": encoder_name, "encoder_weights": encoder_weights}
        arch_kwargs.update(encoder, encoder_depth=encoder_depth, pad_mode=pad_mode)
        super().__init__(
            num_classes, "DeepLabV3", encoder_output_stride=encoder_output_stride, **arch_kwargs
        )


@MODELS.register(
    "pspnet",
    description="PSPNet (Zhao et al. 2017) via segmentation-models-pytorch.",
)
class PSPNet(SMPModel):
    """PSPNet (Zhao et al. 2017, "Pyramid Scene Parsing Network") from smp.

    The encoder (3 stages by default, output stride 8) feeds a pyramid pooling module; see
    :class:`SMPModel` for padding, normalisation and the layer aliases (``decoder`` is the
    pyramid pooling output, ``[B, psp_out_channels, H/8, W/8]`` by default). The encoder
    arguments (``encoder_name``, ``encoder_weights``, ``encoder_depth`` 1 to 5, default 3
    as in smp) and ``pad_mode`` are those of :class:`SMPModel`.

    Args:
        num_classes: number of output classes.
        psp_out_channels: channels of the pyramid pooling output (default 512).
        encoder_depth: encoder stages (default 3).
        encoder_name: smp encoder name.
        encoder_weights: ``None`` (random) or smp weights name.
        pad_mode: how inputs are padded to the output stride.
        **arch_kwargs: further ``smp.PSPNet`` arguments.

    Raises:
        ConfigError: see :class:`SMPModel`; also a ``psp_out_channels`` below 1.
        CheckpointError: see :class:`SMPModel`.
    """

    tiny_kwargs: ClassVar[dict[str, Any]] = {**_TINY_ENCODER, "psp_out_channels": 16}

    def __init__(
        self,
        num_classes: int,
        *,
        psp_out_channels: int = 512,
        encoder_depth: int = 3,
        pad_mode: str = "reflect",
        encoder_name: str = DEFAULT_ENCODER,
        encoder_weights: str | None = None,
        **arch_kwargs: Any,
    ) -> None:
        arch_kwargs["psp_out_channels"] = check_positive_int(psp_out_channels, "psp_out_channels")
        arch_kwargs.update(encoder_name=encoder_name, encoder_weights=encoder_weights)
        super().__init__(
            num_classes, "PSPNet", pad_mode=pad_mode, encoder_depth=encoder_depth, **arch_kwargs
        )
