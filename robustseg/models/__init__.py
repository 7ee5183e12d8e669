"""Segmentation models honouring the :class:`SegModel` contract; registry ``MODELS``.

Built-ins: ``segformer`` (transformers), ``transformers`` (any transformers
``AutoModelForSemanticSegmentation`` from a directory or hub id), ``deeplabv3``, ``pspnet``
and ``smp`` (any segmentation-models-pytorch architecture, optionally from a weights file),
``module`` (your own ``nn.Module``, see :func:`wrap_module`), and ``onnx`` (a deployed
ONNX file, :mod:`robustseg.models.onnx`). Every registered factory
has a ``tiny_kwargs`` dict giving a CPU-test-sized configuration. transformers and smp are
imported only when a model is built.

Persistence lives here too: :mod:`robustseg.models.build` (``build_model`` from a registry
spec, ``model_spec``) and :mod:`robustseg.models.checkpoint` (``save_model``, ``load_model``,
``load_state``, ``read_metadata``; safetensors files in :mod:`robustseg.models.safetensors_file`).
:mod:`robustseg.engine` re-exports them, and this package never imports the engine.
"""

from robustseg.models import checkpoint_entry, factory, torchscript
from robustseg.models.base import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    LayerTap,
    SegModel,
    check_images,
    unchecked_inputs,
)
from robustseg.models.class_map import ClassMap
from robustseg.models.onnx import entry as onnx_entry
from robustseg.models.segformer import SEGFORMER_VARIANTS, SegFormer
from robustseg.models.smp_models import DeepLabV3, PSPNet, SMPModel
from robustseg.models.transformers_auto import TransformersModel
from robustseg.models.wrap import WrappedModule, wrap_module

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "SEGFORMER_VARIANTS",
    "ClassMap",
    "DeepLabV3",
    "LayerTap",
    "PSPNet",
    "SMPModel",
    "SegFormer",
    "SegModel",
    "TransformersModel",
    "WrappedModule",
    "check_images",
    "checkpoint_entry",
    "factory",
    "onnx_entry",
    "torchscript",
    "unchecked_inputs",
    "wrap_module",
]
