"""The binomial test and the corrections of SegCertify (robustseg.certify.stats), checked
against scipy and against exact integer sums."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import torch

from robustseg.certify import stats
from robustseg.errors import UnknownNameError

scipy_stats = pytest.importorskip("scipy.stats")


def exact_tail(k: int, n: int, tau: float) -> float:
    """``P[X >= k]``, ``X ~ Bin(n, tau)``, as an exact rational sum (math.comb)."""
    t = Fraction(tau)
    return float(sum(math.comb(n, j) * t**j * (1 - t) ** (n - j) for j in range(k, n + 1)))


@pytest.mark.parametrize("n", [1, 2, 7, 30])
@pytest.mark.parametrize("z", [0.0, 0.3, 1.0, 2.5])
def test_pvalues_equal_exact_sums_on_small_n(n: int, z: float) -> None:
    tau = stats.phi(z)
    got = stats.binomial_pvalues(torch.arange(n + 1), n, z)
    want = torch.tensor([exact_tail(k, n, tau) for k in range(n + 1)], dtype=torch.float64)
    assert got.dtype == torch.float64
    torch.testing.assert_close(got, want, rtol=1e-12, atol=0.0)


@pytest.mark.parametrize("n", [100, 1000, 10_000])
@pytest.mark.parametrize("radius_over_sigma", [0.0, 0.48, 1.0, 2.0, 3.0])
def test_pvalues_equal_scipy_binomtest(n: int, radius_over_sigma: float) -> None:
    tau = stats.phi(radius_over_sigma)
    counts = torch.unique(torch.linspace(0, n, 61).round().long())
    got = stats.binomial_pvalues(counts, n, radius_over_sigma).numpy()
    want = np.array(
        [scipy_stats.binomtest(int(k), n, tau, alternative="greater").pvalue for k in counts]
    )
    tiny = want < 1e-300  # scipy's tail underflows to 0 there; ours stays a positive float
    np.testing.assert_allclose(got[~tiny], want[~tiny], rtol=1e-9, atol=0.0)
    assert (got[tiny] < 1e-290).all()


def test_pvalues_at_extreme_radii_are_finite() -> None:
    p = stats.binomial_pvalues(torch.tensor([0, 5, 10]), 10, 40.0)  # 1 - tau underflows
    assert torch.isfinite(p).all()
    assert float(p[0]) == 1.0 and float(p[2]) == pytest.approx(1.0)


def holm_by_definition(p: np.ndarray, alpha: float) -> np.ndarray:
    """Holm (1979) written out: reject the smallest while p_(i) <= alpha / (m - i)."""
    order = np.argsort(p, kind="stable")
    reject = np.zeros(len(p), dtype=bool)
    for rank, index in enumerate(order):
        if p[index] > alpha / (len(p) - rank):
            break
        reject[index] = True
    return reject


def test_holm_and_bonferroni_equal_their_definitions() -> None:
    rng = np.random.default_rng(0)
    alpha = 0.05
    for trial in range(20):
        m = int(rng.integers(1, 200))
        p = rng.uniform(0, 1, m) ** (1 + 6 * rng.uniform())  # many small p-values
        if trial % 4 == 0:
            p[: m // 2] = p[0]  # ties
        got_holm = stats.holm(torch.from_numpy(p)[None], alpha)[0].numpy()
        got_bonf = stats.bonferroni(torch.from_numpy(p)[None], alpha)[0].numpy()
        np.testing.assert_array_equal(got_holm, holm_by_definition(p, alpha))
        np.testing.assert_array_equal(got_bonf, p <= alpha / m)
        assert (got_holm >= got_bonf).all()  # Holm is uniformly more powerful


def test_holm_treats_each_row_as_its_own_family() -> None:
    p = torch.tensor([[0.001, 0.02, 0.5], [0.001, 0.9, 0.9]], dtype=torch.float64)
    got = stats.holm(p, 0.05)
    assert got.tolist() == [[True, True, False], [True, False, False]]


def test_unknown_correction_suggests_the_closest() -> None:
    with pytest.raises(UnknownNameError, match="holm"):
        stats.correct(torch.zeros(1, 3, dtype=torch.float64), 0.1, "hlom")
