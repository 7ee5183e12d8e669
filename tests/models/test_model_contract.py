"""The SegModel contract (robustseg.testing.contract_models) over every registered model,
built-ins and plugins, and the built-ins that must be there."""

from __future__ import annotations

from robustseg import MODELS
from robustseg.testing.contract_models import *  # noqa: F403  (the contract's tests)

#: The built-in models: a missing one fails (it is never skipped).
BUILTIN = (
    "checkpoint",
    "deeplabv3",
    "factory",
    "module",
    "onnx",
    "pspnet",
    "segformer",
    "smp",
    "torchscript",
    "transformers",
)


def test_builtin_models_are_registered() -> None:
    missing = [name for name in BUILTIN if name not in MODELS.list()]
    assert not missing, f"built-in models missing from MODELS: {missing}"
    for name in BUILTIN:
        assert MODELS.entry(name).source == "robustseg"
