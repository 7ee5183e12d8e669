"""Attack losses: the registry, the SegPGD / CosPGD weightings, targeted signs, plugins."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from attack_helpers import make_batch, make_tiny

from robustseg import ATTACKS
from robustseg.attacks.losses import LOSSES, cospgd_loss, cross_entropy_loss, segpgd_loss
from robustseg.errors import UnknownNameError

KW = {"ignore_index": 255}


def _logits_labels(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    logits = torch.randn(2, 4, 6, 7, generator=gen)
    labels = torch.randint(0, 4, (2, 6, 7), generator=gen)
    labels[0, 0] = 255
    return logits, labels


def test_registry_lists_builtins() -> None:
    assert {"ce", "segpgd", "cospgd"} <= set(LOSSES.list())
    with pytest.raises(UnknownNameError, match="Did you mean 'ce'"):
        LOSSES.get("cee")


def test_ce_is_mean_over_valid_pixels_and_targeted_negates() -> None:
    logits, labels = _logits_labels()
    valid = labels != 255
    per_pixel = F.cross_entropy(logits, labels, ignore_index=255, reduction="none")
    expected = per_pixel[valid].mean()
    got = cross_entropy_loss(logits, labels, step=1, steps=1, targeted=False, **KW)
    torch.testing.assert_close(got, expected)
    neg = cross_entropy_loss(logits, labels, step=1, steps=1, targeted=True, **KW)
    torch.testing.assert_close(neg, -expected)


def test_segpgd_weights_follow_lambda_schedule() -> None:
    logits, labels = _logits_labels(1)
    valid = labels != 255
    ce = F.cross_entropy(logits, labels, ignore_index=255, reduction="none")
    correct = (logits.argmax(1) == labels) & valid
    wrong = ~correct & valid
    steps = 5
    for step in (1, 3, 5):
        lam = (step - 1) / (2 * steps)
        expected = ((1 - lam) * ce[correct].sum() + lam * ce[wrong].sum()) / valid.sum()
        got = segpgd_loss(logits, labels, step=step, steps=steps, targeted=False, **KW)
        torch.testing.assert_close(got, expected)
    # Step 1: only correctly classified pixels count.
    only_correct = ce[correct].sum() / valid.sum()
    torch.testing.assert_close(
        segpgd_loss(logits, labels, step=1, steps=steps, targeted=False, **KW), only_correct
    )
    # Targeted: pixels already at the target weigh lam, the others 1 - lam; negated.
    lam = (3 - 1) / (2 * steps)
    expected = ((1 - lam) * ce[wrong].sum() + lam * ce[correct].sum()) / valid.sum()
    got = segpgd_loss(logits, labels, step=3, steps=steps, targeted=True, **KW)
    torch.testing.assert_close(got, -expected)


def test_cospgd_weight_is_cosine_of_softmax_and_one_hot() -> None:
    logits, labels = _logits_labels(2)
    valid = labels != 255
    ce = F.cross_entropy(logits, labels, ignore_index=255, reduction="none")
    one_hot = F.one_hot(labels.clamp(0, 3), 4).permute(0, 3, 1, 2).float()
    cos = F.cosine_similarity(logits.softmax(1), one_hot, dim=1)
    expected = (cos * ce)[valid].sum() / valid.sum()
    got = cospgd_loss(logits, labels, step=1, steps=1, targeted=False, **KW)
    torch.testing.assert_close(got, expected)
    expected_t = ((1 - cos) * ce)[valid].sum() / valid.sum()
    got_t = cospgd_loss(logits, labels, step=1, steps=1, targeted=True, **KW)
    torch.testing.assert_close(got_t, -expected_t)


def test_cospgd_weight_is_detached() -> None:
    logits, labels = _logits_labels(3)
    logits.requires_grad_(True)
    (grad,) = torch.autograd.grad(
        cospgd_loss(logits, labels, step=1, steps=1, targeted=False, **KW), logits
    )
    ce = F.cross_entropy(logits, labels, ignore_index=255, reduction="none")
    with torch.no_grad():
        probs = logits.softmax(1)
        cos = probs.gather(1, labels.clamp(0, 3)[:, None])[:, 0] / probs.norm(dim=1)
    valid = labels != 255
    (ref,) = torch.autograd.grad((cos * ce)[valid].sum() / valid.sum(), logits)
    torch.testing.assert_close(grad, ref)


@pytest.mark.parametrize("loss", ["segpgd", "cospgd"])
def test_pgd_with_loss_equals_named_attack(loss: str) -> None:
    model = make_tiny(seed=2)
    images, labels = make_batch(2, seed=3)
    via_pgd = ATTACKS.create("pgd", loss=loss, eps=0.03, steps=4, seed=9)(model, images, labels)
    named = ATTACKS.create(loss, eps=0.03, steps=4, seed=9)(model, images, labels)
    assert torch.equal(via_pgd, named)


def test_plugin_loss_is_used_without_reimplementing_the_step() -> None:
    calls: list[tuple[int, int]] = []
    model = make_tiny(seed=2)
    images, labels = make_batch(2, seed=3)
    with LOSSES.scope():

        @LOSSES.register("flip-ce")
        def flip_ce(
            logits: torch.Tensor,
            labels: torch.Tensor,
            *,
            step: int,
            steps: int,
            ignore_index: int,
            targeted: bool,
        ) -> torch.Tensor:
            """Minus CE (a loss that makes the attack help the model)."""
            calls.append((step, steps))
            return -F.cross_entropy(logits, labels, ignore_index=ignore_index)

        attack = ATTACKS.create("pgd", loss="flip-ce", eps=0.03, steps=3)
        helped = attack(model, images, labels)
        assert attack.describe()["loss"] == "flip-ce"
    assert "flip-ce" not in LOSSES
    assert calls == [(1, 3), (2, 3), (3, 3)]
    with torch.no_grad():
        clean = F.cross_entropy(model(images), labels, ignore_index=255)
        after = F.cross_entropy(model(helped), labels, ignore_index=255)
    assert after < clean


def test_callable_loss_accepted() -> None:
    model = make_tiny(seed=2)
    images, labels = make_batch(1, seed=3)
    attack = ATTACKS.create("pgd", loss=cross_entropy_loss, eps=0.03, steps=2)
    assert attack.describe()["loss"] == "cross_entropy_loss"
    ref = ATTACKS.create("pgd", eps=0.03, steps=2)(model, images, labels)
    assert torch.equal(attack(model, images, labels), ref)


class _CountingModel(torch.nn.Module):
    """The tiny model, counting its forwards."""

    def __init__(self) -> None:
        super().__init__()
        self.inner = make_tiny(seed=2)
        self.calls = 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return self.inner(x)


@pytest.mark.parametrize("name", ["pgd", "fgsm"])
def test_loss_asking_for_clean_logits_gets_them_once_per_batch(name: str) -> None:
    """A loss that declares ``clean_logits`` receives the clean prediction, computed once
    (one forward more than the steps); a loss that does not declare it costs no forward."""
    model = _CountingModel()
    images, labels = make_batch(2, seed=3)
    with torch.no_grad():
        expected = model.inner(images)
    received: list[torch.Tensor] = []
    with LOSSES.scope():

        @LOSSES.register("kl-to-clean")
        def kl_to_clean(
            logits: torch.Tensor,
            labels: torch.Tensor,
            *,
            clean_logits: torch.Tensor,
            **unused: object,
        ) -> torch.Tensor:
            """KL(softmax(clean) || softmax(adv))."""
            received.append(clean_logits)
            log_p = clean_logits.log_softmax(dim=1)
            return (log_p.exp() * (log_p - logits.log_softmax(dim=1))).sum(dim=1).mean()

        steps = {"steps": 3} if name == "pgd" else {}
        attack = ATTACKS.create(name, loss="kl-to-clean", eps=0.03, **steps)
        model.calls = 0
        adv = attack(model, images, labels)
        assert model.calls == 1 + steps.get("steps", 1)
    assert len(received) == steps.get("steps", 1)
    assert all(r is received[0] for r in received)
    torch.testing.assert_close(received[0], expected)
    assert not received[0].requires_grad
    assert float((adv - images).abs().max()) > 0.0
    model.calls = 0
    ATTACKS.create(name, eps=0.03, **steps)(model, images, labels)
    assert model.calls == steps.get("steps", 1)


from robustseg.testing.contract_attack_losses import *  # noqa: E402, F403  (the contract)
