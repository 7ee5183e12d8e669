"""``random-search``: no gradients, the square schedule, the criterion, the contract."""

from __future__ import annotations

import pytest
import torch
from attack_helpers import TinySeg, make_batch, make_tiny

import robustseg.attacks.random_search  # noqa: F401 - registers random-search
from robustseg import ATTACKS
from robustseg.attacks.random_search import RandomSearch, square_fraction
from robustseg.attacks.steps import per_image_score
from robustseg.errors import ConfigError


class _Recording(TinySeg):
    """A TinySeg that records, per forward, whether autograd was on and the input."""

    def __init__(self) -> None:
        super().__init__()
        self.grad_enabled: list[bool] = []

    def predict(self, x_normalized: torch.Tensor) -> torch.Tensor:
        self.grad_enabled.append(torch.is_grad_enabled())
        return super().predict(x_normalized)


def _trained(steps: int = 60) -> TinySeg:
    """A tiny conv net trained a few steps: the label is the dominant colour channel."""
    model = make_tiny(seed=1).train()
    images, labels = _colour_batch(16, seed=1)
    optimizer = torch.optim.Adam(model.parameters(), lr=0.02)
    for _ in range(steps):
        optimizer.zero_grad()
        torch.nn.functional.cross_entropy(model(images), labels).backward()
        optimizer.step()
    return model.eval()


def _colour_batch(batch: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    images = torch.nn.functional.avg_pool2d(torch.rand(batch, 3, 32, 32, generator=gen), 5, 1, 2)
    return images, images.argmax(dim=1)


def _score(model: torch.nn.Module, images: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return per_image_score(model(images), labels, ignore_index=255, targeted=False)


def test_registered_and_arguments_checked() -> None:
    attack = ATTACKS.create("random-search", eps=0.02, queries=7, p_init=0.2)
    assert isinstance(attack, RandomSearch) and attack.norm == "linf"
    assert attack.describe()["queries"] == 7 and attack.describe()["p_init"] == 0.2
    with pytest.raises(ConfigError, match=r"`queries` to be an int >= 1, but got 0"):
        ATTACKS.create("random-search", queries=0)
    with pytest.raises(ConfigError, match=r"`p_init` to be a finite float in \[1e-06, 1\]"):
        ATTACKS.create("random-search", p_init=1.5)
    with pytest.raises(ConfigError, match=r"`norm` to be one of 'linf', but got 'l2'"):
        ATTACKS.create("random-search", norm="l2")


def test_square_schedule() -> None:
    """Square Attack's halvings at 10, 50, 200, ... of 10 000 iterations, rescaled."""
    fractions = [square_fraction(0.1, q, 10_000) for q in (0, 10, 11, 51, 201, 9_999)]
    assert fractions == [0.1, 0.1, 0.05, 0.025, 0.0125, 0.1 / 512]
    assert square_fraction(0.1, 50, 100) == square_fraction(0.1, 5_000, 10_000) == 0.1 / 128


def test_no_gradients_one_forward_per_query() -> None:
    model = _Recording().eval()
    images, labels = make_batch(2)
    adv = ATTACKS.create("random-search", eps=0.03, queries=12)(model, images, labels)
    assert model.grad_enabled == [False] * (1 + 12)  # the start, then one per query
    assert float((adv - images).abs().max()) == pytest.approx(0.03)
    assert float(adv.min()) >= 0.0 and float(adv.max()) <= 1.0


def test_search_improves_on_its_start_and_on_random_noise() -> None:
    """The kept point is never worse than the start (the stripes), and the search beats
    uniform sign noise of the same radius on a trained model."""
    model = _trained()
    images, labels = _colour_batch(4, seed=7)
    start = ATTACKS.create("random-search", eps=0.05, queries=1, seed=3)(model, images, labels)
    searched = ATTACKS.create("random-search", eps=0.05, queries=80, seed=3)(model, images, labels)
    gen = torch.Generator().manual_seed(0)
    noise = (images + 0.05 * torch.randn(images.shape, generator=gen).sign()).clamp(0, 1)
    clean, first, best = (_score(model, x, labels) for x in (images, start, searched))
    assert bool((best >= first).all()) and float(best.mean()) > float(first.mean())
    assert float(best.mean()) > float(_score(model, noise, labels).mean()) > float(clean.mean())


def test_fooled_images_are_final_and_stop_the_search() -> None:
    """Once all of an image's valid pixels are fooled it is kept, whatever its batch-mates
    do; when every image is there, no more queries are spent."""
    model = _Recording().eval()
    with torch.no_grad():
        model.conv2.bias.copy_(torch.tensor([10.0, 0.0, 0.0]))  # always predicts class 0
    images, labels = make_batch(2)
    labels = labels.masked_fill(labels != 255, 1)  # every valid pixel is wrong
    adv = ATTACKS.create("random-search", eps=0.03, queries=50)(model, images, labels)
    assert len(model.grad_enabled) == 1  # the start, then it stops
    assert bool((_score(model, adv, labels) == 1.0).all())


def test_targeted_search_moves_towards_the_target() -> None:
    model = _trained()
    images, labels = _colour_batch(2, seed=7)
    target = torch.full_like(labels, 2)
    adv = ATTACKS.create("random-search", eps=0.1, queries=80)(model, images, labels)
    targeted = ATTACKS.create("random-search", eps=0.1, queries=80, targeted=True)(
        model, images, labels, target_mask=target
    )
    with torch.no_grad():
        hit = [float((model(x).argmax(1) == 2).float().mean()) for x in (images, adv, targeted)]
    assert hit[2] > hit[0] and hit[2] > hit[1]


@pytest.mark.filterwarnings("ignore:TF32 acceleration on top of oneDNN")
def test_contract_seeds_and_batch_mates() -> None:
    images, labels = make_batch(2, seed=5)
    model = make_tiny()
    attack = ATTACKS.create("random-search", eps=0.03, queries=20, seed=11)
    first = attack(model, images, labels)
    torch.rand(3)
    assert torch.equal(first, attack(model, images, labels))
    assert not torch.equal(first, ATTACKS.create("random-search", eps=0.03, queries=20)(
        model, images, labels
    ))  # fmt: skip
    with torch.backends.mkldnn.flags(enabled=False):
        pair = attack(model, images, labels, sample_ids=[7, 8])
        alone = attack(model, images[:1], labels[:1], sample_ids=[7])
        swapped = attack(model, images.flip(0), labels.flip(0), sample_ids=[8, 7])
    torch.testing.assert_close(pair[:1], alone, atol=1e-5, rtol=0)
    torch.testing.assert_close(pair, swapped.flip(0), atol=1e-5, rtol=0)


def test_contract_modes_dtypes_and_ball() -> None:
    images, labels = make_batch(2)
    model = make_tiny().train()
    model.bn.eval()
    modes = {n: m.training for n, m in model.named_modules()}
    attack = ATTACKS.create("random-search", eps=0.03, queries=5)
    for x in (images, images.double()):
        adv = attack(model, x, labels)
        assert adv.dtype == x.dtype and not adv.requires_grad
        assert float((adv - x).abs().max()) <= 0.03 + 1e-6
    assert {n: m.training for n, m in model.named_modules()} == modes
    assert all(p.grad is None for p in model.parameters())
    assert torch.equal(ATTACKS.create("random-search", eps=0.0)(model, images, labels), images)
