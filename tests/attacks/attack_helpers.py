"""Helpers of the attack tests: a tiny conv SegModel, a batch, building attacks with few steps."""

from __future__ import annotations

import importlib
import importlib.util
import os
from types import ModuleType

import pytest

from robustseg.testing.contract_attacks import create_attack, requires
from robustseg.testing.tiny import HEIGHT, NUM_CLASSES, WIDTH, TinySeg, make_batch, make_tiny

__all__ = [
    "HAVE_TORCHATTACKS",
    "HEIGHT",
    "NUM_CLASSES",
    "WIDTH",
    "TinySeg",
    "create_attack",
    "make_batch",
    "make_tiny",
    "require_advlib",
    "require_torchattacks",
    "requires",
]

HAVE_TORCHATTACKS = importlib.util.find_spec("torchattacks") is not None


def require_torchattacks() -> ModuleType:
    """torchattacks, the one optional dependency of these tests.

    Without it the test is skipped on a developer machine, but fails under CI (``CI``
    set), where .ci/setup installs it: a missing built-in never turns into a skip there.
    """
    if not HAVE_TORCHATTACKS:
        if os.environ.get("CI"):
            raise RuntimeError(
                "torchattacks is not installed, but CI is set (.ci/setup installs it)"
            )
        pytest.skip(
            "torchattacks is not installed (pip install --no-deps torchattacks)",
            allow_module_level=True,
        )
    return importlib.import_module("torchattacks")


def require_advlib() -> ModuleType:
    """adv-lib, for ``advlib:*`` entries: skipped where absent, a failure under CI (``CI``
    set), where .ci/setup installs it."""
    if importlib.util.find_spec("adv_lib") is None:
        if os.environ.get("CI"):
            raise RuntimeError("adv-lib is not installed, but CI is set (.ci/setup installs it)")
        pytest.skip("adv-lib is not installed (pip install 'robustseg[advlib]')")
    return importlib.import_module("adv_lib")
