"""The distance contract, checked for every selected entry of ``DISTANCES``.

A distance ``d(clean, adv)`` of two feature maps ``[B, ...]`` is a finite scalar: zero on
identical inputs when it declares ``zero_on_identical`` (the default) and smaller than on
different inputs in any case, positive for different inputs, symmetric exactly when it
declares ``symmetric`` (the default), differentiable in both inputs, and a
``ConfigError`` for inputs of different shapes, without a batch dimension or not tensors.
"""

from __future__ import annotations

import pytest
import torch

from robustseg import DISTANCES
from robustseg.errors import ConfigError
from robustseg.testing.expect import expect
from robustseg.testing.selection import contract_names

__all__ = [
    "DISTANCE_NAMES",
    "features",
    "test_distance_gradients_reach_both_inputs",
    "test_distance_identical_inputs",
    "test_distance_positive_for_different_inputs",
    "test_distance_shape_errors",
    "test_distance_symmetry",
]

DISTANCE_NAMES = contract_names("distances")


def features(seed: int, shape: tuple[int, ...] = (4, 6, 5, 5)) -> torch.Tensor:
    """Gaussian features of ``shape`` drawn from ``seed``."""
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(shape, generator=generator)


@pytest.mark.parametrize("name", DISTANCE_NAMES)
def test_distance_identical_inputs(name: str) -> None:
    distance = DISTANCES.create(name)
    a, b = features(0), features(1)
    same = float(distance(a, a.clone()))
    other = float(distance(a, b))
    if getattr(distance, "zero_on_identical", True):
        expect(same == pytest.approx(0.0, abs=1e-6), f"'{name}' is {same} on identical inputs")
    expect(same < other, f"'{name}' is not smaller on identical ({same}) than on other inputs")


@pytest.mark.parametrize("name", DISTANCE_NAMES)
def test_distance_positive_for_different_inputs(name: str) -> None:
    distance = DISTANCES.create(name)
    a = features(0)
    for b in (features(1), a + 0.1 * features(2)):
        value = distance(a, b)
        expect(value.ndim == 0, f"'{name}' returned shape {tuple(value.shape)}, not a scalar")
        expect(torch.isfinite(value), f"'{name}' returned {float(value)}")
        expect(float(value) > 0, f"'{name}' is {float(value)} <= 0 on different inputs")


@pytest.mark.parametrize("name", DISTANCE_NAMES)
def test_distance_symmetry(name: str) -> None:
    distance = DISTANCES.create(name)
    a, b = features(0), features(1)
    forward, backward = float(distance(a, b)), float(distance(b, a))
    if getattr(distance, "symmetric", True):
        expect(
            forward == pytest.approx(backward, rel=1e-5, abs=1e-7),
            f"'{name}' declares symmetric but d(a, b) = {forward} != d(b, a) = {backward}",
        )
    else:
        expect(
            forward != pytest.approx(backward, rel=1e-3),
            f"'{name}' declares symmetric = False but d(a, b) == d(b, a)",
        )


@pytest.mark.parametrize("name", DISTANCE_NAMES)
def test_distance_gradients_reach_both_inputs(name: str) -> None:
    distance = DISTANCES.create(name)
    a = features(0).requires_grad_(True)
    b = features(1).requires_grad_(True)
    distance(a, b).backward()
    for which, x in (("clean", a), ("adv", b)):
        expect(
            x.grad is not None and float(x.grad.abs().sum()) > 0,
            f"'{name}' gives no gradient to its {which} input",
        )


@pytest.mark.parametrize("name", DISTANCE_NAMES)
def test_distance_shape_errors(name: str) -> None:
    distance = DISTANCES.create(name)
    with pytest.raises(ConfigError, match="same shape"):
        distance(features(0), features(1, (4, 6, 5, 4)))
    with pytest.raises(ConfigError, match="batch dimension"):
        distance(torch.ones(5), torch.ones(5))
    with pytest.raises(ConfigError, match=r"torch\.Tensor"):
        distance([1.0, 2.0], features(1))
