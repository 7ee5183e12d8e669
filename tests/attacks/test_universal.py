"""The universal perturbation (``universal``): fitted on training images of a trained tiny
model (synthetic-indoor free space, 32 px), applied to held-out test images."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from attack_helpers import TinySeg, make_batch, make_tiny

from robustseg import ATTACKS, DATASETS
from robustseg.attacks import Universal
from robustseg.errors import ConfigError
from robustseg.metrics import confusion_matrix, mean_iou

SIZE = 32
TOL = 1e-6


def _stack(split: str, num_items: int) -> tuple[torch.Tensor, torch.Tensor]:
    data = DATASETS.create("synthetic-indoor", split=split, image_size=SIZE, num_items=num_items)
    images, labels = zip(*(data[i] for i in range(len(data))), strict=True)
    return torch.stack(images), torch.stack(labels)


@functools.cache
def _setup() -> tuple[TinySeg, list[tuple[torch.Tensor, torch.Tensor]], Any]:
    """A TinySeg trained 100 Adam steps on 48 training scenes; 6 training batches of 8;
    16 test scenes (other scenes than the training ones)."""
    images, labels = _stack("train", 48)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = TinySeg(num_classes=2, width=16).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=0.02)
    for _ in range(100):
        optimizer.zero_grad()
        torch.nn.functional.cross_entropy(model(images), labels, ignore_index=255).backward()
        optimizer.step()
    model.eval().requires_grad_(False)
    batches = [(images[i : i + 8], labels[i : i + 8]) for i in range(0, 48, 8)]
    return model, batches, _stack("test", 16)


def _miou(model: torch.nn.Module, images: torch.Tensor, labels: torch.Tensor) -> float:
    with torch.no_grad():
        prediction = model(images).argmax(dim=1)
    return float(mean_iou(confusion_matrix(prediction, labels, 2)))


def _obstacle_as_free(model: torch.nn.Module, images: torch.Tensor, labels: torch.Tensor) -> float:
    with torch.no_grad():
        prediction = model(images).argmax(dim=1)
    obstacle = labels == 0
    return float((prediction[obstacle] == 1).float().mean())


def _sign_noise(images: torch.Tensor, eps: float, seed: int = 0) -> torch.Tensor:
    """Random +-eps noise, one pattern for all images: the corners of the L-inf ball."""
    gen = torch.Generator().manual_seed(seed)
    noise = torch.rand(1, *images.shape[1:], generator=gen).mul(2).sub(1).sign()
    return (images + eps * noise).clamp(0.0, 1.0)


def _fit(**kwargs: Any) -> Universal:
    model, batches, _ = _setup()
    attack = ATTACKS.create("universal", **{"steps": 60, **kwargs})
    assert isinstance(attack, Universal)
    return attack.fit(model, batches)


@pytest.mark.parametrize("eps", [0.03, 0.06])
def test_lowers_miou_on_held_out_images_more_than_noise(eps: float) -> None:
    model, _, (images, labels) = _setup()
    attack = _fit(eps=eps)
    adv = attack(model, images, labels)
    assert float((adv - images).abs().max()) <= eps + TOL
    assert float(adv.min()) >= 0.0 and float(adv.max()) <= 1.0
    clean = _miou(model, images, labels)
    assert clean > 0.5, f"the model did not learn (clean mIoU {clean:.3f})"
    noise = min(_miou(model, _sign_noise(images, eps, seed), labels) for seed in range(3))
    universal = _miou(model, adv, labels)
    assert universal < noise - 0.05, (clean, noise, universal)
    # One perturbation for all: every image moved by the same delta (where not clipped).
    delta = adv - images
    inside = (images + attack.perturbation > 0) & (images + attack.perturbation < 1)
    expected = attack.perturbation.expand_as(delta)
    torch.testing.assert_close(delta[inside], expected[inside], atol=1e-6, rtol=0)


def test_obstacle_to_free_raises_the_obstacle_as_free_rate() -> None:
    model, _, (images, labels) = _setup()
    attack = _fit(eps=0.06, target="obstacle-to-free", free_class=1)
    clean = _obstacle_as_free(model, images, labels)
    noise = _obstacle_as_free(model, _sign_noise(images, 0.06), labels)
    adversarial = _obstacle_as_free(model, attack(model, images, labels), labels)
    assert adversarial > max(clean, noise) + 0.1, (clean, noise, adversarial)


def test_one_step_matches_the_formula() -> None:
    """From zero, one L-inf step is ``clamp(alpha * sign(grad CE(model(clip(x)))), +-eps)``
    with the gradient of the batch's mean CE: computed here with plain autograd."""
    model, batches, _ = _setup()
    images, labels = batches[0]
    attack = ATTACKS.create("universal", eps=0.03, alpha=0.05, steps=1, random_start=False)
    attack.fit(model, batches[:1])
    delta = torch.zeros(1, 3, SIZE, SIZE, requires_grad=True)
    loss = torch.nn.functional.cross_entropy(
        model((images + delta).clamp(0, 1)), labels, ignore_index=255
    )
    (grad,) = torch.autograd.grad(loss, delta)
    expected = (0.05 * grad.sign()).clamp(-0.03, 0.03)[0]
    torch.testing.assert_close(attack.perturbation, expected, atol=0, rtol=0)


def test_l2_stays_in_the_l2_ball_at_every_size() -> None:
    model, _, (images, labels) = _setup()
    attack = _fit(eps=0.5, norm="l2", steps=20)
    assert float(attack.perturbation.norm()) <= 0.5 + TOL
    assert float(attack.perturbation.norm()) > 0.25  # it uses its budget
    for height, width in ((SIZE, SIZE), (48, 64), (20, 24)):
        small = torch.nn.functional.interpolate(images[:3], size=(height, width), mode="bilinear")
        small = small.clamp(0, 1)
        adv = attack(model, small, torch.zeros(3, height, width, dtype=torch.long))
        norms = (adv - small).flatten(1).norm(dim=1)
        assert float(norms.max()) <= 0.5 + TOL, (height, width, norms)
        assert float(adv.min()) >= 0.0 and float(adv.max()) <= 1.0
    clean = _miou(model, images, labels)
    assert _miou(model, attack(model, images, labels), labels) < clean


def test_size_learns_at_a_fixed_resolution() -> None:
    model = _setup()[0]
    attack = _fit(eps=0.03, size=(16, 24), steps=10)
    assert attack.perturbation.shape == (3, 16, 24)
    assert attack.describe()["size"] == [16, 24]
    for shape in ((SIZE, SIZE), (37, 61)):
        test = torch.rand(2, 3, *shape, generator=torch.Generator().manual_seed(1))
        adv = attack(model, test, torch.zeros(2, *shape, dtype=torch.long))
        assert adv.shape == test.shape
        assert float((adv - test).abs().max()) <= 0.03 + TOL
    # Without size it is learnt at the first training batch's size.
    assert _fit(eps=0.03, steps=2).perturbation.shape == (3, SIZE, SIZE)


def test_eps_zero_and_no_random_start() -> None:
    model, _, (images, labels) = _setup()
    attack = _fit(eps=0.0, steps=3)
    assert torch.count_nonzero(attack.perturbation) == 0
    assert torch.equal(attack(model, images, labels), images)
    start_only = _fit(eps=0.03, steps=1, alpha=1e-9)
    assert float(start_only.perturbation.abs().max()) > 0.02  # a random start in the cube
    assert _fit(eps=0.03, steps=1, alpha=1e-9, random_start=False).perturbation.abs().max() < 1e-8


def test_save_image_writes_the_amplified_perturbation(tmp_path: Path) -> None:
    from PIL import Image

    attack = _fit(eps=0.03, size=(16, 24), steps=5)
    path = attack.save_image(tmp_path / "universal.png")
    with Image.open(path) as image:
        rgb = np.asarray(image.convert("RGB"))
    assert rgb.shape == (16, 24, 3)
    delta = attack.perturbation.permute(1, 2, 0).numpy()
    peak = float(np.abs(delta).max())
    expected = np.clip(0.5 + delta / (2 * peak), 0, 1) * 255 + 0.5
    assert np.abs(rgb.astype(np.float64) - expected.astype(np.uint8)).max() <= 1
    assert rgb.max() == 255 or rgb.min() == 0  # amplified to the full range
    with pytest.raises(ConfigError, match="fit it on training images first"):
        ATTACKS.create("universal").save_image(tmp_path / "none.png")


def test_arguments_checked() -> None:
    attack = ATTACKS.create("universal", eps=0.03, steps=20)
    assert attack.describe()["alpha"] == pytest.approx(2.5 * 0.03 / 20)
    described = attack.describe()
    assert {"steps", "alpha", "loss", "size", "random_start"} <= set(described)
    assert described["loss"] == "ce" and described["size"] is None
    with pytest.raises(ConfigError, match=r"`size` to be None, an int or a pair"):
        ATTACKS.create("universal", size=(3, 4, 5))
    with pytest.raises(ConfigError, match=r"`size` to be an int >= 1, but got 0"):
        ATTACKS.create("universal", size=0)
    with pytest.raises(ConfigError, match=r"`alpha` to be a finite float > 0"):
        ATTACKS.create("universal", alpha=0)
    with pytest.raises(ConfigError, match=r"`steps` to be an int >= 1"):
        ATTACKS.create("universal", steps=0)
    with pytest.raises(ConfigError, match=r"Unknown attack loss 'cee'"):
        ATTACKS.create("universal", loss="cee")


def test_applies_to_other_models_and_dtypes() -> None:
    """Fitted on one model, the perturbation applies to any model and to float64 images."""
    attack = _fit(eps=0.03, steps=3)
    images, labels = make_batch(2, seed=3, height=SIZE, width=SIZE)
    adv = attack(make_tiny(), images.double(), labels)
    assert adv.dtype == torch.float64
    assert float((adv - images.double()).abs().max()) <= 0.03 + 1e-12


def test_fits_from_a_dataloader_and_mixed_sizes() -> None:
    """A DataLoader is iterated again for more steps than one pass; batches of another
    size than the first are trained through the resized perturbation."""
    model = _setup()[0]
    data = DATASETS.create("synthetic-indoor", split="train", image_size=SIZE, num_items=8)
    loader = torch.utils.data.DataLoader(data, batch_size=4)
    attack = ATTACKS.create("universal", eps=0.03, steps=5).fit(model, loader)
    assert attack.fit_info == {"steps": 5, "batches": 2, "images": 8}
    images, labels = next(iter(loader))
    large = torch.nn.functional.interpolate(images, size=(48, 48), mode="bilinear").clamp(0, 1)
    large_labels = torch.nn.functional.interpolate(labels[:, None].float(), size=(48, 48))
    mixed = [(images, labels), (large, large_labels[:, 0].long())]
    fitted = ATTACKS.create("universal", eps=0.03, steps=4).fit(model, mixed)
    assert fitted.perturbation.shape == (3, SIZE, SIZE)
    assert float(fitted.perturbation.abs().max()) <= 0.03
    alone = ATTACKS.create("universal", eps=0.03, steps=4).fit(model, mixed[:1])
    assert fitted.fit_digest() != alone.fit_digest()  # the 48 px batch took its steps
