"""APGD specifics: checkpoints, step-size control, early stop, cost, L2, restarts, strength."""

from __future__ import annotations

from typing import Any

import pytest
import torch
from attack_helpers import make_batch, make_tiny
from test_pgd import _SavedTensorMeter

from robustseg import ATTACKS
from robustseg.attacks.apgd import INITIAL_STEP, checkpoints, run_apgd
from robustseg.attacks.losses import LOSSES
from robustseg.attacks.steps import per_image_score
from robustseg.errors import ConfigError
from robustseg.metrics import per_image_confusion, per_image_miou


class _RowCounter(torch.nn.Module):
    """A model that counts the forwards it runs and the image rows it sees."""

    def __init__(self, inner: torch.nn.Module) -> None:
        super().__init__()
        self.inner = inner
        self.calls = 0
        self.rows = 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        self.rows += x.shape[0]
        return self.inner(x)


def test_checkpoints_follow_croce_and_hein() -> None:
    # p = 0, 0.22, 0.41, 0.57, 0.70, 0.80, 0.87, 0.93, 0.99: w_j = ceil(p_j * N).
    assert checkpoints(100) == [22, 41, 57, 70, 80, 87, 93, 99]
    assert checkpoints(300) == [66, 123, 171, 210, 240, 261, 279, 297]
    assert checkpoints(10) == [3, 5, 6, 7, 8, 9]
    assert checkpoints(1) == []


def _trend_loss(sign: float) -> Any:
    """A plugin loss whose value moves with the iteration (zero gradient)."""

    def trend(logits: torch.Tensor, labels: torch.Tensor, *, step: int, **unused: Any):
        return sign * step + 0.0 * logits.sum()

    return trend


def test_step_halves_at_every_checkpoint_when_the_loss_never_rises() -> None:
    model = make_tiny()
    images, labels = make_batch(2)
    steps, eps = 20, 0.03
    falling = run_apgd(model, _trend_loss(-1.0), images, labels, images.clone(),
                       eps=eps, norm="linf", steps=steps)  # fmt: skip
    rising = run_apgd(model, _trend_loss(1.0), images, labels, images.clone(),
                      eps=eps, norm="linf", steps=steps)  # fmt: skip
    assert falling.halvings.tolist() == [len(checkpoints(steps))] * 2
    expected = INITIAL_STEP * eps * 0.5 ** len(checkpoints(steps))
    torch.testing.assert_close(falling.step_size, torch.full((2,), expected))
    assert rising.halvings.tolist() == [0, 0]
    torch.testing.assert_close(rising.step_size, torch.full((2,), INITIAL_STEP * eps))


def test_step_halving_happens_on_a_real_loss() -> None:
    model = make_tiny(seed=1)
    images, labels = make_batch(2, seed=1)
    run = run_apgd(model, LOSSES.get("ce"), images, labels, images.clone(),
                   eps=0.02, norm="linf", steps=25)  # fmt: skip
    assert bool((run.halvings > 0).all()), run.halvings
    torch.testing.assert_close(run.step_size, 2 * 0.02 * 0.5 ** run.halvings.double().float())
    assert float((run.adv - images).abs().max()) <= 0.02 + 1e-6


def test_one_forward_per_iteration_and_the_start() -> None:
    model = _RowCounter(make_tiny())
    images, labels = make_batch(2)
    ATTACKS.create("apgd", eps=0.03, steps=7)(model, images, labels)
    assert model.calls == 7 + 1  # the start, then one per iteration (the last without backward)


def test_early_stop_removes_fooled_images_from_the_batch() -> None:
    """Image 0's labels are all wrong at the start: it leaves before the first step, and
    every later forward carries image 1 only."""
    inner = make_tiny(seed=2)
    images, _ = make_batch(2, seed=2)
    with torch.no_grad():
        pred = inner(images).argmax(dim=1)
    labels = torch.stack([(pred[0] + 1) % 3, pred[1]])
    steps = 6
    counts = {}
    results = {}
    for early_stop in (False, True):
        model = _RowCounter(inner)
        attack = ATTACKS.create("apgd", eps=0.01, steps=steps, random_start=False,
                                early_stop=early_stop)  # fmt: skip
        results[early_stop] = attack(model, images, labels)
        counts[early_stop] = model.rows
    assert counts[False] == 2 * (steps + 1)
    assert counts[True] == 2 + steps
    assert torch.equal(results[True][0], images[0])  # left at its (already fooled) start
    assert torch.equal(results[True][1], results[False][1])  # the other image is unaffected


def test_early_stop_reports_fooled_images_as_such() -> None:
    model = make_tiny(seed=3)
    images, labels = make_batch(2, seed=3)
    labels[1] = 255  # no valid pixel: nothing to do, it leaves at once
    run = run_apgd(model, LOSSES.get("ce"), images, labels, images.clone(),
                   eps=0.01, norm="linf", steps=5, early_stop=True)  # fmt: skip
    assert run.iterations.tolist() == [5, 0]


def test_l2_variant_stays_in_the_l2_ball() -> None:
    model = make_tiny(seed=4)
    images, labels = make_batch(2, seed=4)
    adv = ATTACKS.create("apgd", norm="l2", eps=0.5, steps=10)(model, images, labels)
    norms = (adv - images).flatten(1).norm(dim=1)
    assert float(norms.max()) <= 0.5 + 1e-5
    assert float(norms.min()) > 0.25
    assert float(adv.min()) >= 0.0 and float(adv.max()) <= 1.0


def test_restarts_keep_the_per_image_best() -> None:
    model = make_tiny(seed=5)
    images, labels = make_batch(4, seed=5)
    one = ATTACKS.create("apgd", eps=0.02, steps=4, seed=2)(model, images, labels)
    three = ATTACKS.create("apgd", eps=0.02, steps=4, restarts=3, seed=2)(model, images, labels)
    with torch.no_grad():
        score_one = per_image_score(model(one), labels, ignore_index=255, targeted=False)
        score_three = per_image_score(model(three), labels, ignore_index=255, targeted=False)
    assert bool((score_three >= score_one).all())
    assert float(score_three.sum()) > float(score_one.sum())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_at_least_as_strong_as_pgd_with_the_same_steps(seed: int) -> None:
    """On tiny fixed models, 10 APGD iterations fool at least as many pixels as 10 PGD
    steps (mean over the batch), and never a pixel fewer than PGD on an image by more
    than two pixels."""
    model = make_tiny(seed=seed)
    images, labels = make_batch(4, seed=seed)
    scores = {}
    for name in ("pgd", "apgd"):
        adv = ATTACKS.create(name, eps=0.02, steps=10, seed=1)(model, images, labels)
        with torch.no_grad():
            scores[name] = per_image_score(model(adv), labels, ignore_index=255, targeted=False)
    pixels = (labels != 255).flatten(1).sum(dim=1)
    assert float(scores["apgd"].mean()) >= float(scores["pgd"].mean())
    assert bool((scores["apgd"] * pixels >= scores["pgd"] * pixels - 2).all())


def test_targeted_apgd_moves_pixels_to_the_target() -> None:
    model = make_tiny(seed=6)
    images, labels = make_batch(2, seed=6)
    target = torch.zeros_like(labels)
    attack = ATTACKS.create("apgd", eps=0.05, steps=10, loss="masked-ce", targeted=True)
    adv = attack(model, images, labels, target_mask=target)
    with torch.no_grad():
        before = per_image_score(model(images), target, ignore_index=255, targeted=True)
        after = per_image_score(model(adv), target, ignore_index=255, targeted=True)
    assert bool((after > before).all())


@pytest.mark.parametrize("loss", ["ce", "balanced-masked-ce", "js"])
def test_memory_does_not_grow_with_steps(loss: str) -> None:
    model = make_tiny(seed=7)
    images, labels = make_batch(2, seed=7)
    peaks = []
    for steps in (3, 15):
        meter = _SavedTensorMeter()
        with torch.autograd.graph.saved_tensors_hooks(meter.pack, meter.unpack):
            ATTACKS.create("apgd", eps=0.03, steps=steps, loss=loss)(model, images, labels)
        assert meter.live == 0
        peaks.append(meter.peak)
    assert peaks[0] > 0 and peaks[0] == peaks[1]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"steps": 0}, r"Expected argument `steps` to be an int >= 1, but got 0"),
        ({"restarts": 0}, r"`restarts` to be an int >= 1, but got 0"),
        ({"early_stop": "nope"}, r"`early_stop`"),
        ({"random_start": 2}, r"`random_start`"),
        ({"track_loss": "cee"}, r"Unknown attack loss 'cee'. Did you mean 'ce'"),
        ({"loss": 3}, r"`loss`"),
        ({"norm": "l1"}, r"`norm`"),
    ],
)
def test_bad_arguments(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        ATTACKS.create("apgd", **kwargs)


def test_describe_names_every_parameter() -> None:
    described = ATTACKS.create("apgd", eps=0.01, steps=5, loss="js", track_loss="ce").describe()
    assert {k: described[k] for k in ("steps", "loss", "track_loss", "early_stop")} == {
        "steps": 5,
        "loss": "js",
        "track_loss": "ce",
        "early_stop": False,
    }


def test_best_miou_keeps_the_iterate_with_the_lowest_per_image_miou() -> None:
    """The criterion only chooses among the same iterates: by mIoU, an image's result has
    a per-image mIoU no higher than the one chosen by accuracy, and vice versa."""
    model = make_tiny(seed=8)
    images, labels = make_batch(4, seed=8)
    args = {"eps": 0.03, "norm": "linf", "steps": 12}
    by = {
        best: run_apgd(model, LOSSES.get("ce"), images, labels, images.clone(), **args, best=best)
        for best in ("miou", "accuracy")
    }
    with torch.no_grad():
        miou = {
            k: per_image_miou(per_image_confusion(model(r.adv), labels, 3)) for k, r in by.items()
        }
        fooled = {
            k: per_image_score(model(r.adv), labels, ignore_index=255, targeted=False)
            for k, r in by.items()
        }
    assert bool((miou["miou"] <= miou["accuracy"] + 1e-12).all())
    assert bool((fooled["accuracy"] >= fooled["miou"]).all())
    torch.testing.assert_close(by["miou"].score, (1 - miou["miou"]).float())
    with pytest.raises(ConfigError, match=r"Unknown best-iterate criterion `best` 'mio'"):
        ATTACKS.create("apgd", best="mio")
