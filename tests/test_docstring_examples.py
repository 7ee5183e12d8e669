"""The examples in the library's docstrings run and print what they claim."""

from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = [
    "robustseg.registry",
    "robustseg.metrics",
    "robustseg.engine",
    "robustseg.visualize",
    "robustseg.inspection.attack_run",
    "robustseg.attacks.for_dataset",
    "robustseg.datasets.checkpoint_data",
    "robustseg.models.segformer",
    "robustseg.models.wrap",
    "robustseg.datasets.synthetic.indoor",
    "robustseg.models.sliding_window",
    "robustseg.models.activation_checkpointing",
    "robustseg.engine.train_api",
    "robustseg.defenses.as_is",
    "robustseg.defenses.gaussian",
    "robustseg.certify",
    "robustseg.certify.segcertify",
    "robustseg._digest",
    "robustseg.export.onnx_export",
    "robustseg.bench.export_settings",
    "robustseg.rundir.layout",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name: str) -> None:
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0, f"{name} has no docstring examples"
    assert result.failed == 0
