"""An independent SegCertify for the tests: numpy, scipy's binomial test and Holm /
Bonferroni written out, one pixel at a time, as in the paper's reference code
(``multiclassify_utils.certify``: mode of the first n0 samples, ``binom_test(cnt, n, tau,
alternative="greater")``, ``multipletests(ps, alpha, method=correction)``)."""

from __future__ import annotations

import numpy as np
from scipy import stats

ABSTAIN = 255


def holm_reject(p: np.ndarray, alpha: float) -> np.ndarray:
    """Holm (1979): sorted ascending, reject while p_(i) <= alpha / (m - i)."""
    reject = np.zeros(len(p), dtype=bool)
    for rank, index in enumerate(np.argsort(p, kind="stable")):
        if p[index] > alpha / (len(p) - rank):
            break
        reject[index] = True
    return reject


def reference_certify(
    samples: np.ndarray,
    n0: int,
    n: int,
    sigma: float,
    radius: float,
    alpha: float,
    correction: str = "holm",
) -> tuple[np.ndarray, np.ndarray]:
    """(classes with ABSTAIN, p-values) of ``samples [n0 + n, K]`` (predicted classes)."""
    tau = stats.norm.cdf(radius / sigma)
    classes, pvalues = [], []
    for pixel in samples.T:
        c = int(np.argmax(np.bincount(pixel[:n0])))
        count = int(np.sum(pixel[n0:] == c))
        classes.append(c)
        pvalues.append(stats.binomtest(count, n, tau, alternative="greater").pvalue)
    p = np.array(pvalues)
    reject = holm_reject(p, alpha) if correction == "holm" else p <= alpha / len(p)
    return np.where(reject, np.array(classes), ABSTAIN), p
