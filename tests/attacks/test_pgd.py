"""PGD specifics: step size, random start, restarts, L2, grad modes, strength vs clean."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from attack_helpers import create_attack, make_batch, make_tiny

from robustseg import ATTACKS
from robustseg.attacks.steps import per_image_score


def test_default_alpha() -> None:
    assert ATTACKS.create("pgd", eps=0.01, steps=10).alpha == pytest.approx(0.0025)
    assert ATTACKS.create("bim", eps=0.01, steps=10).alpha == pytest.approx(0.00125)
    assert ATTACKS.create("pgd", eps=0.01, steps=4, alpha=0.5).alpha == 0.5


def test_bim_is_pgd_without_random_start() -> None:
    model = make_tiny(seed=1)
    images, labels = make_batch(2, seed=1)
    bim = ATTACKS.create("bim", eps=0.03, steps=4, alpha=0.01)(model, images, labels)
    pgd = ATTACKS.create("pgd", eps=0.03, steps=4, alpha=0.01, random_start=False, seed=5)
    assert torch.equal(bim, pgd(model, images, labels))


def test_seed_changes_the_random_start() -> None:
    model = make_tiny(seed=1)
    images, labels = make_batch(2, seed=1)
    first = ATTACKS.create("pgd", eps=0.03, steps=1, seed=0)(model, images, labels)
    other = ATTACKS.create("pgd", eps=0.03, steps=1, seed=1)(model, images, labels)
    assert not torch.equal(first, other)


def test_restarts_keep_the_per_image_worst_case() -> None:
    """The first restart of a 3-restart run is the 1-restart run (same generator stream),
    so keeping the per-image worst case can only do better, image by image."""
    model = make_tiny(seed=2)
    images, labels = make_batch(4, seed=2)
    one = ATTACKS.create("pgd", eps=0.02, steps=2, seed=4)(model, images, labels)
    three = ATTACKS.create("pgd", eps=0.02, steps=2, restarts=3, seed=4)(model, images, labels)
    with torch.no_grad():
        score_one = per_image_score(model(one), labels, ignore_index=255, targeted=False)
        score_three = per_image_score(model(three), labels, ignore_index=255, targeted=False)
    assert bool((score_three >= score_one).all())
    assert float(score_three.sum()) > float(score_one.sum())
    assert float((three - images).abs().max()) <= 0.02 + 1e-6


def test_l2_ball_and_steps() -> None:
    model = make_tiny(seed=3)
    images, labels = make_batch(2, seed=3)
    adv = ATTACKS.create("pgd", norm="l2", eps=0.5, steps=5)(model, images, labels)
    norms = (adv - images).flatten(1).norm(dim=1)
    assert float(norms.max()) <= 0.5 + 1e-5
    assert float(norms.min()) > 0.25  # the steps move towards the boundary


@pytest.mark.parametrize("name", ["fgsm", "pgd", "bim", "segpgd", "cospgd"])
def test_untargeted_attacks_raise_the_loss(name: str) -> None:
    model = make_tiny(seed=4)
    images, labels = make_batch(2, seed=4)
    adv = create_attack(name, eps=0.03)(model, images, labels)
    with torch.no_grad():
        clean = F.cross_entropy(model(images), labels, ignore_index=255)
        attacked = F.cross_entropy(model(adv), labels, ignore_index=255)
    assert attacked > clean


@pytest.mark.parametrize("name", ["pgd", "fgsm", "ta:PGD"])
def test_works_under_no_grad_and_inference_mode(name: str) -> None:
    model = make_tiny(seed=5)
    images, labels = make_batch(2, seed=5)
    attack = create_attack(name, eps=0.03)
    reference = attack(model, images, labels)
    with torch.no_grad():
        assert torch.equal(attack(model, images, labels), reference)
    with torch.inference_mode():
        frozen_images, frozen_labels = images.clone(), labels.clone()
        assert torch.equal(attack(model, frozen_images, frozen_labels), reference)


class _SavedTensorMeter:
    """Counts the bytes autograd holds for backward (saved tensors) and their peak."""

    def __init__(self) -> None:
        self.live = 0
        self.peak = 0

    def pack(self, tensor: torch.Tensor) -> object:
        meter = self
        size = tensor.numel() * tensor.element_size()

        class Handle:
            def __init__(self) -> None:
                self.tensor = tensor
                meter.live += size
                meter.peak = max(meter.peak, meter.live)

            def __del__(self) -> None:
                meter.live -= size

        return Handle()

    @staticmethod
    def unpack(handle: object) -> torch.Tensor:
        return handle.tensor  # type: ignore[attr-defined]


@pytest.mark.parametrize("name", ["pgd", "segpgd", "cospgd"])
def test_memory_does_not_grow_with_steps(name: str) -> None:
    """The graph of each step is freed before the next: the peak of the bytes autograd
    saves for backward is the same for 2 and for 12 steps, and nothing stays saved."""
    model = make_tiny(seed=6)
    images, labels = make_batch(2, seed=6)
    peaks = []
    for steps in (2, 12):
        meter = _SavedTensorMeter()
        with torch.autograd.graph.saved_tensors_hooks(meter.pack, meter.unpack):
            ATTACKS.create(name, eps=0.03, steps=steps)(model, images, labels)
        assert meter.live == 0
        peaks.append(meter.peak)
    assert peaks[0] > 0 and peaks[0] == peaks[1]


def test_fixed_parameters_are_refused_and_left_out_of_the_signature() -> None:
    import inspect

    from robustseg.attacks import BIM, PGD, SegPGD
    from robustseg.errors import ConfigError

    assert "loss" not in inspect.signature(SegPGD).parameters
    assert {"random_start", "restarts"}.isdisjoint(inspect.signature(BIM).parameters)
    # Every parameter of PGD and of the Attack base is in PGD's public signature.
    assert {"eps", "norm", "seed", "target", "steps", "loss"} <= set(
        inspect.signature(PGD).parameters
    )
    with pytest.raises(ConfigError, match=r"'segpgd' fixes `loss` = 'segpgd'"):
        SegPGD(loss="ce")
    with pytest.raises(ConfigError, match="`random_start`"):
        ATTACKS.create("bim", random_start=True)
    with pytest.raises(ConfigError, match="Did you mean `steps`"):
        ATTACKS.create("segpgd", stepz=3)
