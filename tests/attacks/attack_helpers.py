"""Helpers of the attack tests: a tiny conv SegModel, a batch, building attacks with few steps."""

from __future__ import annotations

import importlib
import importlib.util
import os
from types import ModuleType
from typing import Any

import pytest
import torch
from torch import nn

from robustseg import ATTACKS
from robustseg.attacks.fitted import FittedAttack
from robustseg.errors import ConfigError
from robustseg.models.base import SegModel

#: Image size of the tests: not divisible by 32 (nor by 16).
HEIGHT, WIDTH = 40, 56
NUM_CLASSES = 3
HAVE_TORCHATTACKS = importlib.util.find_spec("torchattacks") is not None


class TinySeg(SegModel):
    """Two 3x3 convolutions with BatchNorm (so train mode differs from eval mode)."""

    def __init__(self, num_classes: int = NUM_CLASSES, width: int = 8) -> None:
        super().__init__(num_classes)
        self.conv1 = nn.Conv2d(3, width, 3, padding=1)
        self.bn = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, num_classes, 3, padding=1)

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        return self.conv2(torch.relu(self.bn(self.conv1(x_normalized))))


def make_tiny(seed: int = 0, num_classes: int = NUM_CLASSES) -> TinySeg:
    """A freshly initialised :class:`TinySeg`, reproducible from ``seed``, in eval mode."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return TinySeg(num_classes).eval()


def make_batch(
    batch: int = 2, seed: int = 0, *, height: int = HEIGHT, width: int = WIDTH
) -> tuple[torch.Tensor, torch.Tensor]:
    """Images in [0, 1] and labels with an ignored 4x4 square in every image."""
    gen = torch.Generator().manual_seed(seed)
    images = torch.rand(batch, 3, height, width, generator=gen)
    labels = torch.randint(0, NUM_CLASSES, (batch, height, width), generator=gen)
    labels[:, :4, :4] = 255
    return images, labels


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


def requires(name: str) -> None:
    """torchattacks for ``ta:*`` entries (see :func:`require_torchattacks`), adv-lib for
    ``advlib:*`` ones."""
    if name.startswith("ta:"):
        require_torchattacks()
    if name.startswith("advlib:"):
        require_advlib()


def create_attack(name: str, **kwargs: Any) -> Any:
    """``ATTACKS.create(name, **kwargs)`` with few steps where the attack takes ``steps``.

    A :class:`~robustseg.attacks.fitted.FittedAttack` (``universal``, ``patch``) comes
    back fitted, on two training images of :func:`make_tiny` (other images than any test
    batch), so the contract checks apply it like any attack. An attack that fixes ``eps``
    (``patch``: no eps ball, ``eps = 1``) is created without the ``eps`` asked for, and a
    check that needs ``eps = 0`` is skipped for it.
    """
    requires(name)
    if name == "random-search":
        kwargs = {"queries": 10, **kwargs}
    fixes_eps = "eps" in getattr(ATTACKS.get(name), "fixed_parameters", {})
    if fixes_eps and kwargs.pop("eps", None) == 0.0:
        pytest.skip(f"'{name}' fixes eps (it has no eps ball to shrink to zero)")
    try:
        attack = ATTACKS.create(name, steps=3, **kwargs)
    except ConfigError as exc:
        if "steps" not in exc.message:
            raise
        attack = ATTACKS.create(name, **kwargs)
    if isinstance(attack, FittedAttack):
        attack.fit(make_tiny(), [make_batch(2, seed=99)])
    return attack


def cli_exit_code(argv: list[str]) -> int:
    """The CLI's exit status (``main`` returns on success and exits otherwise)."""
    from robustseg.cli.app import main

    try:
        main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0
