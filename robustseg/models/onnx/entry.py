"""A deployed ONNX file as a model entry: the ``onnx`` model (:func:`from_onnx`).

The file is read as data (:func:`~robustseg.models.onnx.graph_file.load_graph`), converted
to a torch module whose float weights are trainable parameters (attacks take its
gradients, defenses fine-tune it), and checked against onnxruntime on a probe
(:mod:`~robustseg.models.onnx.parity`). With ``score_with="onnxruntime"`` the model carries
a :class:`RuntimeScorer`: evaluation scores the images crafted on the converted module with
onnxruntime on the original file too.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import os
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from robustseg.errors import ConfigError
from robustseg.models.base import LayerTap, SegModel
from robustseg.models.onnx import graph_file
from robustseg.models.onnx import runtime as _runtime
from robustseg.models.onnx.convention import InputConvention, check_layout, resolve_convention
from robustseg.models.onnx.graph_model import (
    FIXED_SIZE_POLICIES,
    GraphModel,
    RuntimeNet,
    UnnormalizedModel,
    fixed_size_model,
)
from robustseg.models.onnx.parity import DYNAMIC_PROBE, check_parity
from robustseg.models.onnx.runtime import OnnxRuntime
from robustseg.models.wrap import _class_map, check_layer_aliases
from robustseg.registry import MODELS
from robustseg.validation import check_positive_int

__all__ = ["OnnxModel", "RuntimeScorer", "from_onnx", "tiny_files"]

#: The runtimes ``score_with`` accepts.
SCORE_WITH = ("onnxruntime",)


def _convert(graph: Any, source: str, keep: Collection[str] = ()) -> nn.Module:
    """The torch module of ``graph`` (``source`` names the file in errors; ``keep``: module
    paths left unfused, the hidden-layer taps)."""
    from robustseg.models.onnx.to_torch import to_torch

    return to_torch(graph, source=source, keep=keep)


def _tap_paths(layer_aliases: object) -> list[str]:
    """The module paths ``layer_aliases`` taps (checked later, by check_layer_aliases)."""
    if not isinstance(layer_aliases, Mapping):
        return []
    paths = [getattr(target, "path", target) for target in layer_aliases.values()]
    return [path for path in paths if isinstance(path, str)]


def _is_quantized(graph: Any) -> bool:
    from robustseg.models.onnx.quantized_ops import is_quantized

    return bool(is_quantized(graph))


def _converter_name() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"onnx2torch {version('onnx2torch')} + robustseg converters"
    except PackageNotFoundError:  # pragma: no cover - onnx2torch is required to get here
        return "onnx2torch + robustseg converters"


def _sha256(file: Path) -> str:
    digest = hashlib.sha256()
    with open(file, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


class RuntimeScorer:
    """onnxruntime on the original file, through the same pipeline as the converted module
    (convention, fixed-size policy, class map); scoring only, no gradients."""

    def __init__(self, model: SegModel, runtime: OnnxRuntime) -> None:
        self.model, self.runtime = model, runtime

    @property
    def name(self) -> str:
        """The runtime's name, as records say ``scored_with``."""
        return "onnxruntime"

    def __call__(self, x01: torch.Tensor) -> torch.Tensor:
        """Dataset-class logits ``[B, num_classes, H, W]`` of images in [0, 1], one image per
        run as a robot runs the file: a dynamically quantised graph takes its activation
        ranges from the whole input tensor, so in a batch one image's score would depend on
        the others."""
        images = x01.detach().cpu()  # onnxruntime reads CPU arrays
        with torch.no_grad():
            logits = [self.model(images[i : i + 1]) for i in range(images.shape[0])]
        return torch.cat(logits).to(x01.device)


class OnnxModel(UnnormalizedModel):
    """An ONNX file's converted module under the SegModel contract (see :func:`from_onnx`).

    Attributes:
        graph: the converted module in its pipeline (``graph.net`` for a dynamic-size graph,
            ``graph.model.net`` under a fixed-size policy).
        runtime_scorer: the :class:`RuntimeScorer` with ``score_with``, else ``None``.
    """

    def __init__(
        self,
        graph: SegModel,
        num_classes: int,
        *,
        aliases: dict[str, LayerTap],
        info: dict[str, Any],
        runtime_scorer: RuntimeScorer | None = None,
        check_inputs: bool = True,
    ) -> None:
        super().__init__(num_classes, check_inputs=check_inputs)
        self.graph = graph
        self._aliases = aliases
        self._info = info
        # Not a submodule: it holds no parameters and is not moved or saved.
        self.__dict__["_runtime_scorer"] = runtime_scorer

    @property
    def runtime_scorer(self) -> RuntimeScorer | None:
        """The runtime scoring the original file, or ``None``."""
        scorer: RuntimeScorer | None = self.__dict__["_runtime_scorer"]
        return scorer

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        """The graph's dataset-class logits (the input is in [0, 1]: mean 0, std 1)."""
        logits: torch.Tensor = self.graph(x_normalized)  # a call, so hooks on it fire
        return logits

    def layer_aliases(self) -> dict[str, LayerTap]:
        """The ``layer_aliases`` given, tapping modules of the converted graph."""
        return dict(self._aliases)

    def describe(self) -> dict[str, Any]:
        """Where the model comes from and how it was checked (JSON-ready): ``path``,
        ``sha256``, producer, opsets, converter, quantized, gradient source, input
        convention with sources, fixed size and policy, parity."""
        return dict(self._info)


def _bare(file: Path) -> Any:
    """The file's ModelProto without its external data (which says where that data is)."""
    onnx = importlib.import_module("onnx")
    return onnx.load(str(file), load_external_data=False)


def _file_info(graph: Any, file: Path) -> dict[str, Any]:
    return {
        "path": str(file),
        "sha256": _sha256(file),
        "external_data": [p.name for p in graph_file.external_files(_bare(file), file.parent)],
        "producer": {"name": graph.producer_name, "version": graph.producer_version},
        "opsets": {imp.domain or "ai.onnx": int(imp.version) for imp in graph.opset_import},
        "exporter_hints": {
            "ir_version": int(graph.ir_version),
            "graph_name": graph.graph.name,
            "metadata_keys": sorted(p.key for p in graph.metadata_props),
        },
    }


def _fixed_size(shape: list[int | None], layout: str) -> tuple[int, int] | None:
    height, width = (shape[2], shape[3]) if layout == "nchw" else (shape[1], shape[2])
    return (height, width) if height is not None and width is not None else None


def _choice(name: str, value: Any, choices: Sequence[Any]) -> Any:
    if value not in choices:
        raise ConfigError(
            f"Expected argument `{name}` to be one of {list(choices)}, but got {value!r}"
        )
    return value


def _gradient_graph(
    gradient_source: str | os.PathLike[str] | None, graph: Any, names: tuple[str, str]
) -> tuple[Any, str]:
    """The graph whose converted module gives the gradients, and its file."""
    if gradient_source is None:
        return graph, ""
    float_graph = graph_file.load_graph(gradient_source)
    graph_file.graph_io(float_graph, str(gradient_source), *names)
    return float_graph, str(Path(gradient_source).expanduser())


@MODELS.register(
    "onnx",
    description="A deployed ONNX file (converted for gradients, checked against onnxruntime).",
)
def from_onnx(
    path: str,
    num_classes: int,
    *,
    class_map: Any = None,
    model_classes: Sequence[str] | int | None = None,
    input_name: str | None = None,
    output_name: str | None = None,
    value_range: str | None = None,
    channels: str | None = None,
    layout: str | None = None,
    output_layout: str | None = None,
    mean: Sequence[float] | None = None,
    std: Sequence[float] | None = None,
    fixed_size: str = "resize",
    parity_tolerance: float | None = None,
    parity_agreement: float | None = None,
    gradient_source: str | None = None,
    score_with: str | None = None,
    runtime_device: str = "cpu",
    layer_aliases: Mapping[str, str] | None = None,
    check_inputs: bool = True,
) -> OnnxModel:
    """An ONNX file as a :class:`SegModel` (docs/own-data.md: "A deployed ONNX file").

    Args:
        path: the ``.onnx`` file (external-data files next to it).
        num_classes: the dataset's classes.
        class_map: the graph's classes onto the dataset's (:class:`~robustseg.models.ClassMap`).
        model_classes: the graph's class names in output order, or their number.
        input_name: the image input (needed when the graph has several inputs).
        output_name: the logits output (needed when the graph has several outputs).
        value_range: ``"0-1"`` / ``"0-255"``; else the file's metadata, else 0-1.
        channels: ``"rgb"`` / ``"bgr"``; else the file's metadata, else RGB.
        layout: ``"nchw"`` / ``"nhwc"``; else the file's metadata, else NCHW.
        output_layout: the logits' ``"nchw"`` / ``"nhwc"``; else by the output's shape.
        mean: per-channel mean the graph wants subtracted (its units and channel order).
        std: per-channel std the graph wants divided by.
        fixed_size: a static-size graph takes other sizes by ``"resize"`` or ``"window"``.
        parity_tolerance: max-abs logit difference to onnxruntime allowed (float: 1e-3).
        parity_agreement: argmax agreement with onnxruntime required (INT8: 0.95).
        gradient_source: a float ONNX file of the same model for the gradients (INT8 files).
        score_with: ``"onnxruntime"``: evaluations also score with onnxruntime on ``path``.
        runtime_device: ``"cpu"`` or ``"cuda"`` (onnxruntime's CUDA provider, if it has one).
        layer_aliases: alias -> module path in the converted graph, for hidden-layer taps.
        check_inputs: validate every input batch.

    Raises:
        ConfigError: a bad argument, convention or layout, several inputs / outputs and no name.
        CheckpointError: a bad file, a graph the converter cannot handle, a parity failure.
    """
    check_positive_int(num_classes, "num_classes")
    for name, value, choices in (
        ("fixed_size", fixed_size, FIXED_SIZE_POLICIES),
        ("score_with", score_with, (None, *SCORE_WITH)),
        ("runtime_device", runtime_device, ("cpu", "cuda")),
        ("output_layout", output_layout, (None, "nchw", "nhwc")),
    ):
        _choice(name, value, choices)
    return _build(path, num_classes, **{k: v for k, v in locals().items() if k in _OPTIONS})


#: The keyword arguments of :func:`from_onnx` that :func:`_build` takes.
_OPTIONS = frozenset(inspect.signature(from_onnx).parameters) - {"path", "num_classes"}


def _build(
    path: str,
    num_classes: int,
    *,
    class_map: Any,
    model_classes: Sequence[str] | int | None,
    input_name: str | None,
    output_name: str | None,
    value_range: str | None,
    channels: str | None,
    layout: str | None,
    output_layout: str | None,
    mean: Sequence[float] | None,
    std: Sequence[float] | None,
    fixed_size: str,
    parity_tolerance: float | None,
    parity_agreement: float | None,
    gradient_source: str | None,
    score_with: str | None,
    runtime_device: str,
    layer_aliases: Mapping[str, str] | None,
    check_inputs: bool,
) -> OnnxModel:
    read = _read(
        path, input_name, output_name,
        {"value_range": value_range, "channels": channels, "layout": layout, "mean": mean,
         "std": std},
        output_layout,
    )  # fmt: skip
    source_graph, source = _gradient_graph(gradient_source, read.graph, read.names)
    net = _convert(source_graph, source or str(path), keep=_tap_paths(layer_aliases))
    classes = _class_map(class_map, num_classes, model_classes)
    torch_side = read.model(net, num_classes, classes, f"the ONNX file '{path}'")
    runtime = OnnxRuntime(
        read.file, *read.names, read.convention, layout=read.out_layout, device=runtime_device
    )
    runtime_side = read.model(RuntimeNet(runtime), num_classes, classes, f"'{path}'")
    quantized = _is_quantized(read.graph)
    limits = {"tolerance": parity_tolerance, "agreement": parity_agreement}
    parity = check_parity(
        torch_side.raw, runtime_side.raw, size=read.size or DYNAMIC_PROBE, path=str(path),
        quantized=quantized, **limits,
    )  # fmt: skip
    wrapped, net_path = fixed_size_model(torch_side, read.size, fixed_size)
    aliases = check_layer_aliases(net, layer_aliases or {}, prefix=f"graph.{net_path}")
    info = {
        **read.describe(fixed_size),
        "quantized": quantized,
        "gradient_source": source or None,
        "parity": parity,
        "score_with": score_with,
    }
    scorer = None
    if score_with is not None:
        scorer = RuntimeScorer(fixed_size_model(runtime_side, read.size, fixed_size)[0], runtime)
        info["runtime_providers"] = runtime.providers
    return OnnxModel(
        wrapped, num_classes, aliases=aliases, info=info, runtime_scorer=scorer,
        check_inputs=check_inputs,
    )  # fmt: skip


@dataclass(frozen=True)
class _ReadGraph:
    """A loaded, checked graph: its image input and logits output, convention and size."""

    graph: Any
    file: Path
    names: tuple[str, str]
    convention: InputConvention
    shape: list[int | None]
    out_layout: str
    size: tuple[int, int] | None
    output_index: int

    def model(self, net: nn.Module, num_classes: int, classes: Any, what: str) -> GraphModel:
        """``net`` (converted, or the runtime) in the graph's pipeline."""
        return GraphModel(
            net, num_classes, convention=self.convention, layout=self.out_layout,
            classes=classes, batch=self.shape[0], what=what, output_index=self.output_index,
        )  # fmt: skip

    def describe(self, policy: str) -> dict[str, Any]:
        """The file, the converter and the input / output as ``describe()`` records them."""
        return {
            **_file_info(self.graph, self.file),
            "converter": _converter_name(),
            "input": {
                "name": self.names[0],
                "shape": self.shape,
                "convention": self.convention.describe(),
            },
            "output": {"name": self.names[1], "layout": self.out_layout},
            "fixed_size": {"size": list(self.size), "policy": policy} if self.size else None,
        }


def _read(
    path: str,
    input_name: str | None,
    output_name: str | None,
    given: dict[str, Any],
    given_layout: str | None,
) -> _ReadGraph:
    graph = graph_file.load_graph(path)
    names = graph_file.graph_io(graph, str(path), input_name, output_name)
    convention = resolve_convention(graph, str(path), **given)
    shape = graph_file.input_shape(graph, names[0])
    check_layout(convention, shape, str(path))
    return _ReadGraph(
        graph=graph,
        file=Path(path).expanduser(),
        names=names,
        convention=convention,
        shape=shape,
        out_layout=given_layout or _runtime.output_layout(graph_file.output_shape(graph, names[1])),
        size=_fixed_size(shape, convention.layout),
        output_index=[o.name for o in graph.graph.output].index(names[1]),
    )


def _tiny_network(num_classes: int) -> nn.Module:
    """A seeded TinyConvNet with non-trivial batch-norm statistics (folded into distinct
    conv biases when exported)."""
    from robustseg.models._tinynet import TinyConvNet

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        net = TinyConvNet(num_classes)
        for module in net.modules():
            if isinstance(module, nn.BatchNorm2d):
                for stat, low, high in (("running_mean", -0.2, 0.2), ("running_var", 0.5, 1.5)):
                    getattr(module, stat).uniform_(low, high)
    return net.eval()


#: The tiny file's layer aliases: TinyConvNet's stages as onnx2torch names them.
TINY_ALIASES = {
    "encoder.stage1": "stage1/stage1/2/Relu",
    "encoder.stage2": "stage2/stage2/2/Relu",
    "decoder": "decoder/decoder/2/Relu",
}


def tiny_files(folder: Path, num_classes: int) -> dict[str, Any]:
    """Export a tiny network to ONNX (opset 16, dynamic batch and size) into ``folder``;
    the entry's test arguments for it."""
    import warnings

    path = Path(folder) / f"tiny_onnx_{num_classes}.onnx"
    dynamic = {0: "batch", 2: "height", 3: "width"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation warning
        torch.onnx.export(
            _tiny_network(num_classes), (torch.rand(1, 3, 32, 32),), str(path), dynamo=False,
            opset_version=16, input_names=["image"], output_names=["logits"],
            dynamic_axes={"image": dynamic, "logits": dynamic},
        )  # fmt: skip
    return {"path": str(path), "layer_aliases": dict(TINY_ALIASES)}


from_onnx.tiny_files = tiny_files  # type: ignore[attr-defined]
