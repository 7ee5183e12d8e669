"""The ``advlib:<attack>`` adapter: listing, lazy import, class counts, projection, contract."""

from __future__ import annotations

import functools
import importlib.util
import os
import subprocess
import sys
from typing import Any

import pytest
import torch
from attack_helpers import make_batch, make_tiny

import robustseg.attacks.advlib_adapter as adapter
from robustseg import ATTACKS
from robustseg.attacks.advlib_adapter import ENTRIES, INSTALL_HINT
from robustseg.attacks.steps import per_image_score, project_
from robustseg.errors import ConfigError, MissingDependencyError

NAMES = list(ENTRIES)
HAVE_ADVLIB = importlib.util.find_spec("adv_lib") is not None
TOL = 1e-6


def require_advlib() -> Any:
    """``adv_lib.attacks.segmentation``; skipped where adv-lib is absent, except under CI
    (``CI`` set), where .ci/setup installs it."""
    if not HAVE_ADVLIB and os.environ.get("CI"):
        raise RuntimeError("adv-lib is not installed, but CI is set (.ci/setup installs it)")
    return pytest.importorskip("adv_lib.attacks.segmentation")


def _create(name: str, **kwargs: Any) -> Any:
    require_advlib()
    return ATTACKS.create(name, **{"steps": 20, "eps": 0.03, **kwargs})


def _distance(adv: torch.Tensor, images: torch.Tensor, norm: str) -> torch.Tensor:
    delta = (adv - images).flatten(1)
    return delta.abs().amax(dim=1) if norm == "linf" else delta.norm(p=2, dim=1)


@functools.cache
def _trained(num_classes: int = 3, steps: int = 60) -> torch.nn.Module:
    """A tiny conv net trained a few steps on images whose label is the dominant channel
    (built once: attacks leave it unchanged)."""
    model = make_tiny(seed=1, num_classes=num_classes).train()
    images, labels = _colour_batch(16, num_classes, seed=1)
    optimizer = torch.optim.Adam(model.parameters(), lr=0.02)
    for _ in range(steps):
        optimizer.zero_grad()
        torch.nn.functional.cross_entropy(model(images), labels).backward()
        optimizer.step()
    return model.eval()


def _colour_batch(batch: int, num_classes: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    images = torch.nn.functional.avg_pool2d(torch.rand(batch, 3, 32, 32, generator=gen), 5, 1, 2)
    return images, images[:, :num_classes].argmax(dim=1)


def _miou(
    model: torch.nn.Module, images: torch.Tensor, labels: torch.Tensor, classes: int
) -> float:
    with torch.no_grad():
        pred = model(images).argmax(dim=1)
    ious = [
        ((pred == c) & (labels == c)).sum() / ((pred == c) | (labels == c)).sum()
        for c in range(classes)
        if ((pred == c) | (labels == c)).any()
    ]
    return float(torch.stack(ious).mean())


# ------------------------------------------------------------------ without adv-lib
def test_entries_are_listed() -> None:
    assert set(ATTACKS.list("advlib:*")) == set(NAMES)
    assert NAMES == ["advlib:alma_prox", "advlib:asma", "advlib:dag", "advlib:pdgd", "advlib:pdpgd"]
    assert {n: e.norms for n, e in ENTRIES.items()}["advlib:alma_prox"] == ("linf",)


def test_advlib_is_imported_lazily() -> None:
    code = (
        "import sys; import robustseg.attacks.advlib_adapter; from robustseg import ATTACKS; "
        "assert 'advlib:alma_prox' in ATTACKS.list(); ATTACKS.create('pgd'); "
        "print('adv_lib' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "False"


@pytest.mark.parametrize("name", NAMES)
def test_missing_advlib_gives_the_install_hint(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    for module in ("adv_lib", "adv_lib.attacks", "adv_lib.attacks.segmentation"):
        monkeypatch.setitem(sys.modules, module, None)  # makes the import fail
    with pytest.raises(MissingDependencyError, match="needs the package adv-lib") as info:
        ATTACKS.create(name)
    assert info.value.hint == INSTALL_HINT
    assert "robustseg[advlib]" in INSTALL_HINT and "setuptools<81" in INSTALL_HINT
    assert ATTACKS.create("pgd").name == "pgd"  # the rest of robustseg is unaffected


# ------------------------------------------------------------------ arguments
def test_arguments_pass_through_in_adv_libs_spelling() -> None:
    attack = _create("advlib:dag", gamma=0.01, adv_threshold=0.9, steps=7)
    assert attack.describe()["kwargs"] == {"adv_threshold": 0.9, "γ": 0.01}
    assert attack._call_kwargs() == {
        "max_iter": 7, "targeted": False, "p": float("inf"), "adv_threshold": 0.9, "γ": 0.01
    }  # fmt: skip
    alma = _create("advlib:alma_prox", scale_gamma=0.05, mu_init=0.5)
    assert alma.describe()["kwargs"] == {"scale_γ": 0.05, "μ_init": 0.5}
    assert _create("advlib:pdpgd", norm="l2")._call_kwargs()["norm"] == 2.0
    assert ATTACKS.create("advlib:pdgd").steps == 500  # adv-lib's default


def test_bad_arguments() -> None:
    require_advlib()
    with pytest.raises(ConfigError, match=r"Unknown argument `decay` for attack 'advlib:dag'"):
        ATTACKS.create("advlib:dag", decay=1.0)
    with pytest.raises(ConfigError, match="Unknown argument `masks`"):
        ATTACKS.create("advlib:dag", masks=None)  # set by the adapter
    with pytest.raises(ConfigError, match=r"`steps` to be an int >= 1"):
        ATTACKS.create("advlib:alma_prox", steps=0)
    with pytest.raises(ConfigError, match=r"`lr_init` to be a finite float"):
        ATTACKS.create("advlib:alma_prox", lr_init="fast")
    with pytest.raises(ConfigError, match=r"`norm` to be one of 'linf', but got 'l2'"):
        ATTACKS.create("advlib:alma_prox", norm="l2")
    with pytest.raises(ConfigError, match=r"`compile` to be a bool"):
        ATTACKS.create("advlib:alma_prox", compile="maybe")
    with pytest.raises(ConfigError, match="Unknown adv-lib attack 'fmn'"):
        adapter.AdvLibAttack("fmn")


def test_asma_runs_targeted() -> None:
    """ASMA ascends its labels' logits: untargeted it would undo misclassifications."""
    attack = _create("advlib:asma")
    assert attack.targeted and attack.describe()["target"] == "obstacle-to-free"
    assert _create("advlib:asma", target="free-to-obstacle").target == "free-to-obstacle"
    with pytest.raises(ConfigError, match=r"'advlib:asma' to be targeted, but got targeted=Fa"):
        _create("advlib:asma", targeted=False)


# ------------------------------------------------------------------ class counts
def test_class_counts_refused_at_the_first_forward() -> None:
    images, labels = make_batch(2)
    two = make_tiny(num_classes=2)
    labels2 = labels.masked_fill(labels == 2, 1)
    attack = _create("advlib:alma_prox")  # created fine: the count is known at the call
    with pytest.raises(ConfigError) as info:
        attack(two, images, labels2)
    assert info.value.message == (
        "Expected a model with at least 3 classes for the untargeted L-inf attack "
        "'advlib:alma_prox', but the model predicts 2: its DLR loss takes the top 3 logits "
        "(top 4 when targeted)"
    )
    # The hint names no adv-lib entry: DAG raised the mIoU of a 2-class model (issue probe).
    assert info.value.hint == "on such models use robustseg's own attacks (pgd, apgd, sea)"
    with pytest.raises(ConfigError, match="at least 4 classes for the targeted L-inf attack"):
        _create("advlib:alma_prox", target="obstacle-to-free")(make_tiny(), images, labels)
    for name in ("advlib:dag", "advlib:pdpgd", "advlib:asma"):  # in their default norm
        adv = _create(name)(two, images, labels2)
        assert float((adv - images).abs().max()) > 0.0, name


@pytest.mark.parametrize("targeted", [False, True])
@pytest.mark.parametrize("name", ["advlib:pdgd", "advlib:dag", "advlib:pdpgd"])
def test_l2_runs_refused_on_two_classes(name: str, targeted: bool) -> None:
    """In L2 these fool little or nothing on 2 classes (benchmarks/advlib_classes.py): one clear
    refusal naming the entry, the norm, the class count and the reason; 3 classes run."""
    images, labels = make_batch(2)
    target = {"target": "obstacle-to-free"} if targeted else {}
    attack = _create(name, norm="l2", eps=0.5, **target)
    with pytest.raises(ConfigError) as info:
        attack(make_tiny(num_classes=2), images, labels.masked_fill(labels == 2, 1))
    mode = "targeted" if targeted else "untargeted"
    assert info.value.message == (
        f"Expected a model with at least 3 classes for the {mode} L2 attack '{name}', but the "
        "model predicts 2: in L2 it was measured to fool little or nothing on 2 classes, far "
        "less than L2 pgd: its minimal-norm point flips 99 % of the pixels (on 2 classes, "
        "every pixel to the other class), far outside the eps ball, and shrunk onto the ball "
        "it keeps too little of the attack"
    )
    adv = attack(make_tiny(), images, labels)  # 3 classes: accepted (no refusal)
    assert adv.shape == images.shape and float(_distance(adv, images, "l2").max()) <= 0.5 + TOL


def test_entries_declare_their_class_counts_per_norm() -> None:
    needed = {
        (name, norm, targeted): entry.needed_classes(norm, targeted)
        for name, entry in ENTRIES.items()
        for norm in entry.norms
        for targeted in (False, True)
    }
    assert {key: n for key, n in needed.items() if n > 2} == {
        ("advlib:alma_prox", "linf", False): 3,
        ("advlib:alma_prox", "linf", True): 4,
        **{(name, "l2", t): 3 for name in ("advlib:dag", "advlib:pdgd", "advlib:pdpgd")
           for t in (False, True)},
    }  # fmt: skip
    assert ENTRIES["advlib:dag"].classes_text() == ">= 2 (l2: >= 3)"
    assert ENTRIES["advlib:alma_prox"].classes_text() == ">= 3 (targeted: >= 4)"


# ------------------------------------------------------------------ the contract
@pytest.mark.parametrize("name", NAMES)
def test_contract_on_a_three_class_model(name: str) -> None:
    """The ball, [0, 1], dtype, modes, frozen flags and no parameter gradient."""
    images, labels = make_batch(2)
    model = make_tiny().train()
    model.bn.eval()
    model.conv1.bias.requires_grad_(False)
    flags = {n: p.requires_grad for n, p in model.named_parameters()}
    modes = {n: m.training for n, m in model.named_modules()}
    attack = _create(name)
    for dtype in (torch.float32, torch.float64):
        x = images.to(dtype)
        adv = attack(model, x, labels)
        assert adv.dtype == dtype and not adv.requires_grad
        assert float(adv.min()) >= 0.0 and float(adv.max()) <= 1.0
        assert float(_distance(adv, x, attack.norm).max()) <= attack.eps + TOL
        assert float((adv - x).abs().max()) > 0.0
    assert {n: p.requires_grad for n, p in model.named_parameters()} == flags
    assert {n: m.training for n, m in model.named_modules()} == modes
    assert all(p.grad is None for p in model.parameters())


@pytest.mark.filterwarnings("ignore:TF32 acceleration on top of oneDNN")
@pytest.mark.parametrize("name", NAMES)
def test_deterministic_and_independent_of_batch_mates(name: str) -> None:
    images, labels = make_batch(2, seed=5)
    model = make_tiny()
    attack = _create(name, seed=11)
    first = attack(model, images, labels)
    torch.rand(3)  # the global RNG state does not matter
    assert torch.equal(first, _create(name, seed=11)(model, images, labels))
    with torch.backends.mkldnn.flags(enabled=False):
        pair = attack(model, images, labels, sample_ids=[7, 8])
        alone = attack(model, images[:1], labels[:1], sample_ids=[7])
    torch.testing.assert_close(pair[:1], alone, atol=1e-5, rtol=0)


def test_random_init_is_seeded() -> None:
    images, labels = make_batch(2)
    model = make_tiny()
    state = torch.get_rng_state()
    runs = [
        _create("advlib:pdgd", random_init=0.5, seed=s)(model, images, labels) for s in (1, 1, 2)
    ]
    assert torch.equal(runs[0], runs[1]) and not torch.equal(runs[0], runs[2])
    assert torch.equal(torch.get_rng_state(), state)  # the caller's generator is untouched


@pytest.mark.parametrize("ignore_index", [255, -1])
def test_ignored_pixels_do_not_count(ignore_index: int) -> None:
    model = make_tiny()
    images, labels = make_batch(2)
    labels = labels.masked_fill(labels == 255, ignore_index)
    attack = _create("advlib:pdpgd", ignore_index=ignore_index)
    first = attack(model, images, labels)
    relabelled = labels.clone()
    relabelled[:, :4, :4] = ignore_index  # already ignored: same result
    assert torch.equal(attack(model, images, relabelled), first)
    more = labels.clone()
    more[:, 20:30, 20:30] = ignore_index
    assert not torch.equal(attack(model, images, more), first)


# ------------------------------------------------------------------ the adaptation
def test_result_is_adv_libs_result_projected() -> None:
    segmentation = require_advlib()
    model = _trained()
    images, labels = _colour_batch(2, 3, seed=3)
    adv = _create("advlib:alma_prox", eps=0.01)(model, images, labels)
    with torch.compiler.set_stance("force_eager"):
        raw = segmentation.alma_prox(model, images, labels, num_steps=20)
    assert float(_distance(raw, images, "linf").max()) > 0.01  # the projection matters
    torch.testing.assert_close(adv, project_(raw.clone(), images, 0.01, "linf"), atol=1e-6, rtol=0)


def test_dag_keeps_its_last_iterate_where_it_fools_too_few_pixels() -> None:
    """adv-lib's DAG returns the clean image until it fools 99 % of the pixels; projected,
    that is no attack at all (zero perturbation before the fallback)."""
    segmentation = require_advlib()
    model = make_tiny()
    images, labels = make_batch(2)
    masks = labels != 255
    raw = segmentation.dag(model, images, labels.masked_fill(~masks, 3), masks=masks, max_iter=3)
    assert torch.equal(raw, images)  # DAG gave up: the clean images
    adv = _create("advlib:dag", steps=3)(model, images, labels)
    assert float((adv - images).abs().max()) == pytest.approx(0.03)
    score = per_image_score(model(adv), labels, ignore_index=255, targeted=False)
    clean = per_image_score(model(images), labels, ignore_index=255, targeted=False)
    assert bool((score > clean).all())
    # Where DAG succeeds, its own result is kept.
    trained = _trained()
    x, y = _colour_batch(2, 3, seed=3)
    ok = segmentation.dag(trained, x, y, max_iter=20)
    assert float(_distance(ok, x, "linf").min()) > 0.0
    torch.testing.assert_close(
        _create("advlib:dag")(trained, x, y),
        project_(ok.clone(), x, 0.03, "linf"),
        atol=1e-6,
        rtol=0,
    )


def test_runs_eagerly_unless_compile_is_set() -> None:
    """alma_prox's proximal operator is torch.compile'd; the adapter does not compile it."""
    require_advlib()
    from torch._dynamo.utils import counters

    images, labels = make_batch(1)
    before = sum(counters["stats"].values())
    _create("advlib:alma_prox", steps=2)(make_tiny(), images, labels)
    assert sum(counters["stats"].values()) == before
    assert _create("advlib:alma_prox", compile=True).describe()["compile"] is True


@pytest.mark.slow
def test_compiled_alma_prox_gives_the_eager_result() -> None:
    """compile=True (minutes on a CPU the first time) changes the speed, not the result."""
    model = _trained()
    images, labels = _colour_batch(2, 3, seed=3)
    eager = _create("advlib:alma_prox", steps=10)(model, images, labels)
    compiled = _create("advlib:alma_prox", steps=10, compile=True)(model, images, labels)
    torch.testing.assert_close(compiled, eager, atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", ["advlib:alma_prox", "advlib:dag", "advlib:pdpgd"])
def test_projected_result_lowers_miou(name: str) -> None:
    model = _trained()
    images, labels = _colour_batch(4, 3, seed=7)
    clean = _miou(model, images, labels, 3)
    adv = _create(name, eps=0.03, steps=60)(model, images, labels)
    assert clean > 0.8
    assert _miou(model, adv, labels, 3) < clean - 0.3
