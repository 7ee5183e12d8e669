"""The TRADES plugin (plugins/robustseg-trades): found through its entry point, and trains."""

from __future__ import annotations

import importlib.metadata
import os
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F

from robustseg import ATTACKS, DATASETS, DEFENSES, MODELS
from robustseg.attacks.losses import LOSSES
from robustseg.errors import ConfigError
from robustseg.seeding import RandomSource


def _installed() -> bool:
    try:
        importlib.metadata.distribution("robustseg-trades")
    except importlib.metadata.PackageNotFoundError:
        return False
    return True


if not _installed():
    if os.environ.get("CI"):
        raise RuntimeError(
            "robustseg-trades is not installed, but CI is set: .ci/setup installs every "
            "plugins/*/ distribution (pip install -e plugins/robustseg-trades)"
        )
    pytest.skip(
        "robustseg-trades is not installed (pip install --no-deps -e plugins/robustseg-trades)",
        allow_module_level=True,
    )


def build_model(name: str, *, seed: int, **kwargs: object) -> torch.nn.Module:
    """``MODELS.create`` with the initialisation seeded (as the engine's build_model)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return MODELS.create(name, **kwargs)


import robustseg_trades  # noqa: E402  (after the installed check)


@pytest.fixture(scope="module")
def batch() -> tuple[torch.Tensor, torch.Tensor]:
    data = DATASETS.create("synthetic-indoor", split="train", image_size=32, num_items=4, seed=1)
    return torch.stack([data[i][0] for i in range(4)]), torch.stack([data[i][1] for i in range(4)])


def test_discovered_through_its_entry_point() -> None:
    entry = DEFENSES.entry("trades")
    assert entry.source == "robustseg-trades"
    assert entry.obj.__module__ == "robustseg_trades"
    status = {p.name: p for p in DEFENSES.plugins()}["trades"]
    assert status.status == "loaded"
    assert status.group == "robustseg.defenses"
    assert "trades" in DEFENSES.list()


def test_listed_by_robustseg_plugins() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "robustseg", "plugins"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "COLUMNS": "200"},
    )
    assert out.returncode == 0, out.stderr
    lines = {line.split()[1]: line for line in out.stdout.splitlines() if "trades" in line}
    assert lines["trades"].startswith("robustseg.defenses")
    assert lines["trades-kl"].startswith("robustseg.attack_losses")
    for line in lines.values():
        assert "robustseg-trades" in line and "loaded" in line


def test_loss_terms_and_kl_attack(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    images, labels = batch
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    defense = DEFENSES.create("trades", beta=2.0, eps=0.02, steps=2)
    _, logs = defense.loss(model, images, labels, sample_ids=[0, 1, 2, 3])
    assert set(logs) == {"ce_clean", "kl", "total"}
    assert logs["kl"] > 0
    assert logs["total"] == pytest.approx(logs["ce_clean"] + 2.0 * logs["kl"], rel=1e-5)
    adv = defense.adversarial_kl(model, images, labels, sample_ids=[0, 1, 2, 3])
    assert float((adv - images).abs().max()) <= 0.02 + 1e-6
    assert float(adv.min()) >= 0.0 and float(adv.max()) <= 1.0
    again = defense.adversarial_kl(model, images, labels, sample_ids=[0, 1, 2, 3])
    assert torch.equal(adv, again)
    assert defense.describe()["attack"]["loss"] == "trades-kl"
    assert defense.describe()["attack"]["version"] == robustseg_trades.__version__
    # The examples raise the KL above that of the random start alone.
    start_only = DEFENSES.create("trades", beta=2.0, eps=0.0)
    assert start_only.loss(model, images, labels)[1]["kl"] < logs["kl"]


def test_trains(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    images, labels = batch
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0).train()
    defense = DEFENSES.create("trades")
    optimizer = torch.optim.SGD(model.parameters(), lr=0.05, momentum=0.9)
    totals = []
    for _ in range(8):
        loss, logs = defense.loss(model, images, labels, sample_ids=[0, 1, 2, 3])
        assert torch.isfinite(loss)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        totals.append(logs["total"])
    assert sum(totals[-2:]) / 2 < sum(totals[:2]) / 2, totals


def test_bad_arguments() -> None:
    with pytest.raises(ConfigError, match="attack"):
        DEFENSES.create("trades", attack="pgd")
    with pytest.raises(ConfigError, match="`beta`"):
        DEFENSES.create("trades", beta=-1.0)
    with pytest.raises(ConfigError, match="`steps`"):
        DEFENSES.create("trades", steps=0)
    with pytest.raises(ConfigError, match="`eps`"):
        DEFENSES.create("trades", eps=2.0)
    with pytest.raises(ConfigError, match="`init_std`"):
        DEFENSES.create("trades", init_std=float("nan"))
    with pytest.raises(ConfigError, match="`sample_ids`"):
        DEFENSES.create("trades").adversarial_kl(
            build_model("segformer", variant="tiny", num_classes=2, seed=0),
            torch.rand(2, 3, 16, 16),
            torch.zeros(2, 16, 16, dtype=torch.long),
            sample_ids=[0],
        )


def _reference_trades(
    model: torch.nn.Module,
    images: torch.Tensor,
    labels: torch.Tensor,
    start: torch.Tensor,
    *,
    beta: float,
    eps: float,
    steps: int,
    alpha: float,
) -> tuple[torch.Tensor, dict[str, float]]:
    """TRADES written out in plain torch, independently of the plugin and of robustseg's step
    loop (as robustseg-trades 0.1.0 had it): L-inf PGD on the per-pixel KL to the clean
    prediction in eval mode from ``start``, then CE(clean) + beta * KL in train mode."""
    valid = (labels != 255).float()

    def kl(clean: torch.Tensor, adv: torch.Tensor) -> torch.Tensor:
        p = F.softmax(clean.float(), dim=1)
        per_pixel = F.kl_div(F.log_softmax(adv.float(), dim=1), p, reduction="none").sum(dim=1)
        return (per_pixel * valid).sum() / valid.sum().clamp_min(1)

    model.eval()
    with torch.no_grad():
        clean = model(images)
    adv = start.clone()
    for _ in range(steps):
        adv.requires_grad_(True)
        (grad,) = torch.autograd.grad(kl(clean, model(adv)), adv)
        stepped = adv.detach() + alpha * grad.sign()
        adv = torch.minimum(torch.maximum(stepped, images - eps), images + eps).clamp(0.0, 1.0)
    model.train()
    torch.manual_seed(0)  # the train-mode forwards (dropout) draw from the global RNG
    logits_clean, logits_adv = model(images), model(adv)
    ce = F.cross_entropy(logits_clean, labels, ignore_index=255)
    divergence = kl(logits_clean, logits_adv)
    total = ce + beta * divergence
    logs = {"ce_clean": ce, "kl": divergence, "total": total}
    return adv, {key: float(value.detach()) for key, value in logs.items()}


@pytest.mark.parametrize(
    "kwargs",
    [{"beta": 2.0, "eps": 0.02, "steps": 2}, {"beta": 6.0, "eps": 0.03, "steps": 5, "alpha": 0.01}],
)
def test_same_numbers_as_an_independent_implementation(
    batch: tuple[torch.Tensor, torch.Tensor], kwargs: dict[str, float]
) -> None:
    """The plugin against TRADES written out in the test, from the same seeded start.

    Computed side by side in this process rather than against stored numbers: how float
    kernels round differs between processors, and ``sign()`` turns a 1e-7 difference of a
    near-zero gradient into another step. The default ``init_std`` keeps the first KL
    gradient away from zero; a pixel whose gradient is zero up to rounding may still step
    the other way, so the steps must agree on almost every pixel, not on all of them.
    """
    images, labels = batch
    defense = DEFENSES.create("trades", **kwargs)
    # Two copies of one initialisation: the train-mode forwards update BatchNorm statistics.
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    reference = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    adv = defense.adversarial_kl(model, images, labels)
    torch.manual_seed(0)
    _, got = defense.loss(model, images, labels)
    kl_attack = defense.kl_attack
    noise = RandomSource(0, None, "cpu").normal_(torch.empty_like(images))
    start = (images + kl_attack.init_std * noise).clamp(0.0, 1.0)
    ref_adv, expected = _reference_trades(
        reference,
        images,
        labels,
        start,
        beta=defense.beta,
        eps=kl_attack.eps,
        steps=kl_attack.steps,
        alpha=kl_attack.alpha,
    )
    assert (adv - images).abs().max() <= kl_attack.eps + 1e-6
    agree = ((adv - images).sign() == (ref_adv - images).sign()).float().mean()
    assert agree >= 0.99, f"only {float(agree):.4f} of the perturbation agrees in sign"
    assert float((adv - ref_adv).abs().mean()) <= 0.02 * kl_attack.eps
    assert got["ce_clean"] == pytest.approx(expected["ce_clean"], rel=1e-5)
    assert got["kl"] == pytest.approx(expected["kl"], rel=0.02)
    assert got["total"] == pytest.approx(expected["total"], rel=1e-3)
    assert got["kl"] > 0


def test_start_comes_from_the_random_source(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    """With no steps to take (alpha so small that nothing moves), the start is the result:
    x + init_std * N(0, 1) clipped, the noise drawn per image from (seed, sample id)."""
    images, labels = batch
    defense = DEFENSES.create("trades", eps=0.05, steps=1, alpha=1e-12, init_std=0.01, seed=4)
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    adv = defense.adversarial_kl(model, images, labels, sample_ids=[5, 6, 7, 8])
    noise = RandomSource(4, [5, 6, 7, 8], "cpu").normal_(torch.empty_like(images))
    expected = (images + 0.01 * noise).clamp(0.0, 1.0)
    torch.testing.assert_close(adv, expected, atol=1e-6, rtol=0)
    alone = defense.adversarial_kl(model, images[2:3], labels[2:3], sample_ids=[7])
    torch.testing.assert_close(alone, adv[2:3], atol=1e-6, rtol=0)


def test_kl_loss_is_an_attack_loss_for_pgd(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    """The plugin's loss, found through its entry point, drives pgd: the step loop passes
    it the clean logits, and the attack raises the KL to the clean prediction."""
    images, labels = batch
    assert LOSSES.entry("trades-kl").source == "robustseg-trades"
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0).eval()
    attack = ATTACKS.create("pgd", loss="trades-kl", eps=0.03, steps=3, seed=1)
    adv = attack(model, images, labels)
    loss = LOSSES.get("trades-kl")
    with torch.no_grad():
        clean = model(images)
        start = ATTACKS.create("pgd", loss="trades-kl", eps=0.03, steps=1, alpha=1e-12, seed=1)
        kl_start = loss(
            model(start(model, images, labels)), labels, clean_logits=clean, ignore_index=255
        )
        kl_adv = loss(model(adv), labels, clean_logits=clean, ignore_index=255)
    assert float(kl_adv) > float(kl_start) > 0.0
