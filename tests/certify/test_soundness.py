"""SegCertify is sound: known certificates, unreachable radii, the reference algorithm on the
same samples, and PGD-L2 against the smoothed model (robustseg.certify)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from certify_models import MEAN_IMAGE, Constant, Halfspaces, NoiseFollower
from torch import nn

from robustseg import ATTACKS
from robustseg.certify import ABSTAIN, CertificationWarning, SegCertify, certify
from robustseg.certify.sampling import noisy_predictions
from robustseg.certify.stats import phi_inv
from robustseg.testing.tiny import make_tiny

reference = pytest.importorskip("reference")  # needs scipy


def test_a_model_that_ignores_its_input_is_certified_everywhere() -> None:
    images = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    result = certify(
        Constant().eval(), images, sigma=0.5, n0=5, n=100, alpha=0.001, radius=[0.0, 0.25, 0.5]
    )
    expected = Constant().eval()(images).argmax(dim=1)
    for prediction in result.predictions:
        assert torch.equal(prediction, expected)
    assert (result.counts == 100).all()


def test_a_model_that_follows_the_noise_abstains() -> None:
    result = certify(
        NoiseFollower().eval(), MEAN_IMAGE, sigma=0.25, n0=10, n=200, alpha=0.001, radius=0.0
    )
    assert (result.prediction == ABSTAIN).all()
    share = result.counts.float().mean() / 200
    assert 0.45 < float(share) < 0.6  # a coin flip per pixel (the mode's count, a bit above)


def test_a_radius_beyond_what_n_supports_abstains_everywhere_with_a_warning() -> None:
    sigma, n, alpha = 0.25, 50, 0.001
    bound = sigma * phi_inv(alpha ** (1 / n))  # the bound for a single test
    images = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    with pytest.warns(CertificationWarning) as caught:
        result = certify(
            Constant().eval(), images, sigma=sigma, n0=5, n=n, alpha=alpha,
            radius=[0.0, bound * 1.01],
        )  # fmt: skip
    assert (result.predictions[1] == ABSTAIN).all()  # even where every sample agrees
    assert (result.predictions[0] != ABSTAIN).all()
    message = str(caught[0].message)
    largest = SegCertify(sigma=sigma, n0=5, n=n, alpha=alpha).max_radius(32 * 32)
    assert f"largest certifiable radius is {largest:.4g}" in message
    assert f"{bound:.4g}" in message and "n=50" in message
    assert result.max_radius == pytest.approx(largest)
    # Just below the image's bound, a constant model is still certified: the bound is tight.
    with warnings.catch_warnings():
        warnings.simplefilter("error", CertificationWarning)
        tight = certify(
            Constant().eval(), images, sigma=sigma, n0=5, n=n, alpha=alpha, radius=largest * 0.99
        )
    assert (tight.prediction != ABSTAIN).all()


@pytest.mark.parametrize("correction", ["holm", "bonferroni"])
def test_decisions_equal_the_reference_algorithm_on_the_same_samples(correction: str) -> None:
    model = make_tiny(seed=3)
    images = torch.rand(2, 3, 24, 24, generator=torch.Generator().manual_seed(2))
    sigma, n0, n, alpha, radii = 0.25, 10, 200, 0.01, [0.0, 0.05, 0.15]
    ids, seed = [7, 11], 5
    result = certify(
        model, images, sigma=sigma, n0=n0, n=n, alpha=alpha, radius=radii,
        correction=correction, sample_ids=ids, seed=seed, batch_size=48,
    )  # fmt: skip
    decided = 0
    for b, (image, sample_id) in enumerate(zip(images, ids, strict=True)):
        samples = noisy_predictions(
            model, image, sigma=sigma, seed=seed, sample_id=sample_id, first=0, count=n0 + n
        )
        samples = samples.reshape(n0 + n, -1).numpy()
        for r, radius in enumerate(radii):
            want, p = reference.reference_certify(samples, n0, n, sigma, radius, alpha, correction)
            got = result.predictions[r, b].reshape(-1).numpy()
            np.testing.assert_array_equal(got, want)
            np.testing.assert_allclose(result.pvalues[r, b].reshape(-1).numpy(), p, rtol=1e-9)
            decided += int((want != ABSTAIN).sum())
    total = 2 * len(radii) * 24 * 24
    assert 0 < decided < total  # the comparison covers certified and abstained pixels


class SoftSmoothed(nn.Module):
    """The smoothed model's expected softmax over ``samples`` fresh noise draws per call (as
    log-probabilities): what PGD attacks to move the smoothed prediction."""

    def __init__(self, model: nn.Module, sigma: float, samples: int) -> None:
        super().__init__()
        self.model, self.sigma, self.samples = model, sigma, samples
        self.generator = torch.Generator().manual_seed(123)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        noise = torch.randn((self.samples, *x.shape), generator=self.generator)
        noisy = (x[None] + self.sigma * noise).flatten(0, 1)
        self.model.check_inputs = False
        probs = self.model(noisy).softmax(dim=1).view(self.samples, *x.shape[:1], -1, *x.shape[2:])
        return probs.mean(dim=0).clamp_min(1e-12).log()


def _attack_class_one(
    model: nn.Module, images: torch.Tensor, certified: torch.Tensor, eps: float, sigma: float
) -> torch.Tensor:
    """PGD-L2 (robustseg's) on the smoothed model against the pixels certified as class 1."""
    labels = torch.where(certified == 1, certified, 255)
    attack = ATTACKS.create("pgd", norm="l2", eps=eps, steps=10, seed=0)
    adv = attack(SoftSmoothed(model, sigma, samples=16), images, labels)
    assert float((adv - images).flatten(1).norm(dim=1).max()) <= eps + 1e-5
    return adv


def test_pgd_l2_on_the_smoothed_model_does_not_flip_certified_pixels() -> None:
    image = 0.2 + 0.6 * torch.rand(1, 3, 24, 24, generator=torch.Generator().manual_seed(4))
    sigma, radius = 0.25, 0.15
    model = Halfspaces(image[0], spread=0.6).eval()
    args = {"sigma": sigma, "n0": 10, "n": 300, "alpha": 0.01}
    clean = certify(model, image, radius=radius, sample_ids=[0], **args).prediction
    assert int((clean == 1).sum()) > 50
    flips = {}
    for eps in (0.9 * radius, 3 * radius):
        adv = _attack_class_one(model, image, clean, eps, sigma)
        model.check_inputs = True
        after = certify(model, adv, radius=0.0, sample_ids=[1], **args).prediction
        flips[eps] = int(((clean == 1) & (after == 0)).sum())
    # Below the radius no certified pixel is certified as the other class after the attack
    # (with probability >= 1 - 2 alpha there is none); the same attack at 3 R flips many,
    # so the check is not vacuous: the certificate is tight for this model.
    assert flips[0.9 * radius] == 0
    assert flips[3 * radius] > 20
