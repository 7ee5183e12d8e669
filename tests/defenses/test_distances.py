"""Feature distances: the contract (robustseg.testing.contract_distances) over every
DISTANCES entry, formulas against references."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from robustseg import DISTANCES
from robustseg.errors import ConfigError, UnknownNameError
from robustseg.testing.contract_distances import *  # noqa: F403  (the contract's tests)
from robustseg.testing.contract_distances import features

ALL = DISTANCES.list()


def test_builtins_are_registered() -> None:
    assert {"mse", "l1", "cosine", "kl", "infonce"} <= set(ALL)


def test_mse_and_l1_formulas() -> None:
    a, b = features(0), features(1)
    assert float(DISTANCES.create("mse")(a, b)) == pytest.approx(float(((a - b) ** 2).mean()))
    assert float(DISTANCES.create("l1")(a, b)) == pytest.approx(float((a - b).abs().mean()))


def test_cosine_over_channels_and_samples() -> None:
    a, b = features(0), features(1)
    per_position = 1 - F.cosine_similarity(a, b, dim=1)
    assert float(DISTANCES.create("cosine")(a, b)) == pytest.approx(float(per_position.mean()))
    per_sample = 1 - F.cosine_similarity(a.flatten(1), b.flatten(1), dim=1)
    value = DISTANCES.create("cosine", over="sample")(a, b)
    assert float(value) == pytest.approx(float(per_sample.mean()))
    # Scale-invariant, and zero channel vectors on both sides count as identical.
    assert float(DISTANCES.create("cosine")(a, 3 * a)) == pytest.approx(0.0, abs=1e-6)
    zeros = torch.zeros(2, 3, 4, 4)
    assert float(DISTANCES.create("cosine")(zeros, zeros)) == 0.0
    with pytest.raises(ConfigError, match="over"):
        DISTANCES.create("cosine", over="pixel")


@pytest.mark.parametrize("temperature", [1.0, 0.5, 4.0])
def test_kl_matches_torch_kl_div(temperature: float) -> None:
    a, b = features(0), features(1)
    p = F.softmax(a.flatten(1) / temperature, dim=1)
    log_q = F.log_softmax(b.flatten(1) / temperature, dim=1)
    reference = F.kl_div(log_q, p, reduction="batchmean")
    value = DISTANCES.create("kl", temperature=temperature)(a, b)
    assert float(value) == pytest.approx(float(reference), rel=1e-5)


def test_infonce_matches_a_loop_reference() -> None:
    a, b = features(0), features(1)
    temperature = 0.2
    u = F.normalize(a.mean(dim=(2, 3)), dim=1)
    v = F.normalize(b.mean(dim=(2, 3)), dim=1)
    terms = []
    for i in range(a.shape[0]):
        row = torch.stack([u[i] @ v[j] for j in range(a.shape[0])]) / temperature
        col = torch.stack([u[j] @ v[i] for j in range(a.shape[0])]) / temperature
        terms.append(-(row[i] - torch.logsumexp(row, 0)) - (col[i] - torch.logsumexp(col, 0)))
    reference = torch.stack(terms).mean() / 2
    value = DISTANCES.create("infonce", temperature=temperature)(a, b)
    assert float(value) == pytest.approx(float(reference), rel=1e-5)
    with pytest.raises(ConfigError, match="at least 2"):
        DISTANCES.create("infonce")(a[:1], b[:1])


@pytest.mark.parametrize("name", ["kl", "infonce"])
@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), "1"])
def test_bad_temperature(name: str, bad: object) -> None:
    with pytest.raises(ConfigError, match="temperature"):
        DISTANCES.create(name, temperature=bad)


def test_unknown_distance_suggests() -> None:
    with pytest.raises(UnknownNameError, match="Did you mean 'mse'"):
        DISTANCES.create("mes")


@pytest.mark.parametrize(
    ("name", "arguments", "message"),
    [
        ("kl", {"temperature": 0.0}, "`temperature` of distance 'kl' to be a finite float > 0"),
        ("infonce", {"temperature": True}, "`temperature` of distance 'infonce' to be a float"),
        ("cosine", {"eps": -1.0}, "`eps` of distance 'cosine' to be a finite float > 0"),
    ],
)
def test_bad_parameters_name_the_distance(
    name: str, arguments: dict[str, object], message: str
) -> None:
    with pytest.raises(ConfigError, match=message):
        DISTANCES.create(name, **arguments)


def test_temperature_defaults_are_described() -> None:
    assert DISTANCES.create("kl").describe() == {"name": "kl", "temperature": 1.0}
    assert DISTANCES.create("infonce").describe() == {"name": "infonce", "temperature": 0.1}
