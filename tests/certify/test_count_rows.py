"""A certified cell's count rows give the certificates' counts at any radius.

``count_rows`` keeps, per image, how many pixels have each (label, majority, count); the
counts recomputed from them by ``certified_counts`` must equal those of
``CertifiedResult.confusion`` for Holm and Bonferroni, at radii the rows were never
certified at, with ignored labels in the images.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from certify_models import Halfspaces

from robustseg.bench.certified_counts import certified_counts, count_rows
from robustseg.certify import CertificationWarning, certify
from robustseg.errors import ConfigError

RADII = [0.0, 0.1, 0.2, 0.3, 0.45]


@pytest.mark.parametrize("correction", ["holm", "bonferroni"])
def test_counts_from_rows_equal_the_certificates(correction: str) -> None:
    images = torch.rand(3, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    model = Halfspaces(images[:1], spread=1.0).eval()  # graded margins: partial certificates
    labels = torch.randint(0, 2, (3, 16, 16), generator=torch.Generator().manual_seed(1))
    labels[1, :3] = 255
    with pytest.warns(CertificationWarning, match="radius 0.45 cannot be certified"):
        result = certify(
            model, images, sigma=0.25, n0=8, n=200, alpha=0.01, radius=RADII,
            correction=correction, sample_ids=[4, 5, 6],
        )  # fmt: skip
    rows = count_rows(result.majority, result.counts, labels, [0, 1, 2], num_classes=2, n=200)
    assert rows[:, 4].sum() == 3 * 16 * 16  # every pixel, ignored ones too
    counts, smoothed = certified_counts(
        rows, num_images=3, num_classes=2, n=200, sigma=0.25, alpha=0.01,
        correction=correction, radii=RADII,
    )  # fmt: skip
    expected = result.confusion(labels)
    assert torch.equal(counts, expected)
    assert torch.equal(smoothed, result.smoothed_confusion(labels))
    abstained = expected[..., -1].sum(dim=(1, 2))
    assert 0 < abstained[1] < abstained[-2]  # some pixels certified, some not
    assert abstained[-1] == (labels != 255).sum()  # beyond reach: every pixel abstains


def test_holm_certifies_more_than_bonferroni_from_the_same_rows() -> None:
    images = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(2))
    model = Halfspaces(images, spread=1.0).eval()
    labels = torch.zeros(1, 16, 16, dtype=torch.long)
    result = certify(model, images, sigma=0.25, n0=8, n=200, alpha=0.01, radius=0.2)
    rows = count_rows(result.majority, result.counts, labels, [0], num_classes=2, n=200)
    settings = {"num_images": 1, "num_classes": 2, "n": 200, "sigma": 0.25, "alpha": 0.01}
    holm = certified_counts(rows, correction="holm", radii=[0.2], **settings)[0]
    bonferroni = certified_counts(rows, correction="bonferroni", radii=[0.2], **settings)[0]
    assert holm[..., -1].sum() <= bonferroni[..., -1].sum()


def test_rows_out_of_range_are_refused() -> None:
    rows = np.array([[0, 0, 0, 50, 10]])  # k = 50 > n
    with pytest.raises(ConfigError, match="certified rows"):
        certified_counts(
            rows, num_images=1, num_classes=2, n=20, sigma=0.25, alpha=0.01,
            correction="holm", radii=[0.0],
        )  # fmt: skip
