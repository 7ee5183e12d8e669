"""The statistics of SegCertify: the one-sided binomial test and the multiple-testing corrections.

Everything is vectorised over pixels (no Python loop over them) and computed in float64:

- :func:`binomial_pvalues`: ``P[X >= k]`` for ``X ~ Bin(n, tau)``, the p-value of the
  one-sided test of ``p > tau`` after ``k`` successes in ``n`` draws (scipy's
  ``binomtest(k, n, tau, alternative="greater").pvalue``, ``binom.sf(k - 1, n, tau)``). It
  is the regularized incomplete beta ``I_tau(k, n - k + 1)``; robustseg sums the binomial
  probabilities in log space instead (a table of the ``n + 1`` tails, looked up per pixel):
  no underflow however small the tail, a relative error of the order of ``n * 1e-16``
  (from ``lgamma``), and no scipy.
- :func:`holm` and :func:`bonferroni`: which of a family of p-values are rejected at
  family-wise error ``alpha``, with statsmodels' ``multipletests`` rules (``p <= alpha / m``
  for Bonferroni; Holm's step-down ``p_(i) <= alpha / (m - i)`` for ``i = 0, 1, ...`` up to
  the first failure).
- :func:`phi` and :func:`phi_inv`: the standard normal CDF and its inverse (stdlib
  ``statistics.NormalDist``), for ``tau = Phi(R / sigma)`` and ``R = sigma * PhiInv(tau)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from statistics import NormalDist

import torch

from robustseg.validation import unknown_choice

__all__ = [
    "CORRECTIONS",
    "binomial_pvalues",
    "binomial_tail_table",
    "bonferroni",
    "correct",
    "holm",
    "phi",
    "phi_inv",
]

_NORMAL = NormalDist()


def phi(z: float) -> float:
    """The standard normal CDF ``Phi(z)``."""
    return _NORMAL.cdf(z)


def phi_inv(p: float) -> float:
    """The standard normal quantile ``PhiInv(p)`` for ``p`` in (0, 1)."""
    return _NORMAL.inv_cdf(p)


def binomial_tail_table(n: int, z: float) -> torch.Tensor:
    """``log P[X >= k]`` for ``k = 0 .. n`` and ``X ~ Bin(n, Phi(z))``, float64 ``[n + 1]``.

    ``tau = Phi(z)`` is passed as its z-score so that ``log tau`` and ``log(1 - tau)`` are
    both accurate when ``tau`` is close to 1 (large radii): ``1 - Phi(z) = Phi(-z)``.

    Args:
        n: the number of draws, >= 1.
        z: ``R / sigma``, the z-score of the success probability under test.
    """
    log_tau = math.log(phi(z))
    not_tau = phi(-z)
    log_not = math.log(not_tau) if not_tau > 0.0 else -math.inf  # z beyond ~38
    k = torch.arange(n + 1, dtype=torch.float64)
    log_choose = math.lgamma(n + 1) - torch.lgamma(k + 1) - torch.lgamma(n - k + 1)
    failures = torch.where(k < n, (n - k) * log_not, torch.zeros_like(k))  # no 0 * -inf
    log_pmf = log_choose + k * log_tau + failures
    # Tails from the top: logcumsumexp over the reversed pmf.
    tails = torch.logcumsumexp(log_pmf.flip(0), dim=0).flip(0)
    tails[0] = 0.0  # P[X >= 0] = 1 exactly
    return tails.clamp_max(0.0)  # log P <= 0; rounding could leave it a hair above


def binomial_pvalues(counts: torch.Tensor, n: int, z: float) -> torch.Tensor:
    """The one-sided p-values ``P[X >= counts]``, ``X ~ Bin(n, Phi(z))``, float64.

    Args:
        counts: integer successes in ``0 .. n``, any shape.
        n: the number of draws.
        z: ``R / sigma`` (``tau = Phi(z)``).

    Returns:
        p-values of the shape of ``counts``, on its device.
    """
    table = binomial_tail_table(n, z).to(counts.device)
    return table[counts.long()].exp()


def bonferroni(pvalues: torch.Tensor, alpha: float) -> torch.Tensor:
    """Bonferroni: reject ``p <= alpha / m`` in each row of ``pvalues [B, m]`` (bool)."""
    return pvalues <= alpha / float(pvalues.shape[-1])


def holm(pvalues: torch.Tensor, alpha: float) -> torch.Tensor:
    """Holm's step-down correction of each row of ``pvalues [B, m]``: which are rejected.

    Sorted ascending, ``p_(i)`` is rejected while ``p_(j) <= alpha / (m - j)`` for every
    ``j <= i``. Ties cannot change a decision (equal p-values meet increasing thresholds),
    so the sort needs no particular tie order.

    Returns:
        A bool tensor of the shape of ``pvalues``.
    """
    m = pvalues.shape[-1]
    ordered, order = pvalues.sort(dim=-1)
    thresholds = alpha / torch.arange(m, 0, -1, dtype=torch.float64, device=pvalues.device)
    passed = (ordered <= thresholds).to(torch.uint8).cummin(dim=-1).values.bool()
    return torch.empty_like(passed).scatter_(-1, order, passed)


#: The corrections by name: ``correction(pvalues [B, m], alpha) -> rejected [B, m]``.
CORRECTIONS: dict[str, Callable[[torch.Tensor, float], torch.Tensor]] = {
    "holm": holm,
    "bonferroni": bonferroni,
}


def correct(pvalues: torch.Tensor, alpha: float, correction: str) -> torch.Tensor:
    """Apply the correction named ``correction`` to each row of ``pvalues [B, m]``.

    Raises:
        UnknownNameError: an unknown correction, suggesting the closest.
    """
    if correction not in CORRECTIONS:
        raise unknown_choice("correction", str(correction), list(CORRECTIONS))
    return CORRECTIONS[correction](pvalues, alpha)
