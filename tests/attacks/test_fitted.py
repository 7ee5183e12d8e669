"""The fitted-attack protocol (robustseg.attacks.fitted), for every fitted entry of ATTACKS.

Fit on training images of a tiny model, apply to other images; not-fitted errors, the
fit loop's batch handling, determinism, and the save / load round trip with its sidecar.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from attack_helpers import create_attack, make_batch, make_tiny

from robustseg import ATTACKS
from robustseg.attacks import FittedAttack, load_fitted
from robustseg.attacks.fitted_files import sidecar_path
from robustseg.errors import ConfigError

FITTED = [
    name
    for name in ATTACKS.list()
    if isinstance(entry := ATTACKS.get(name), type) and issubclass(entry, FittedAttack)
]
TRAIN = [make_batch(2, seed=20), make_batch(2, seed=21)]


def _unfitted(name: str, **kwargs: object) -> FittedAttack:
    """The attack with 3 steps and its defaults otherwise (a patch has no eps)."""
    attack = ATTACKS.create(name, steps=3, **kwargs)
    assert isinstance(attack, FittedAttack)
    return attack


def test_universal_is_fitted() -> None:
    assert "universal" in FITTED


@pytest.mark.parametrize("name", FITTED)
def test_not_fitted_errors(name: str, tmp_path: Path) -> None:
    attack = _unfitted(name)
    assert not attack.is_fitted and attack.perturbation is None
    images, labels = make_batch(2, seed=1)
    with pytest.raises(ConfigError, match="fit it on training images first"):
        attack(make_tiny(), images, labels)
    with pytest.raises(ConfigError, match="fit it on training images first"):
        attack.fit_digest()
    with pytest.raises(ConfigError, match="fit it on training images first"):
        attack.save(tmp_path / "state.safetensors")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("name", FITTED)
def test_fit_returns_itself_and_records_the_fit(name: str) -> None:
    attack = _unfitted(name)
    described = attack.describe()
    assert attack.fit(make_tiny(), TRAIN) is attack
    assert attack.is_fitted and isinstance(attack.perturbation, torch.Tensor)
    assert attack.fit_info == {"steps": 3, "batches": 2, "images": 4}
    assert attack.describe() == described  # fitting does not change the description
    attack.fit(make_tiny(), TRAIN, steps=5)  # 5 steps cycle over the 2 batches
    assert attack.fit_info == {"steps": 5, "batches": 2, "images": 4}
    assert attack.fit_steps == 5


@pytest.mark.parametrize("name", FITTED)
def test_fit_is_deterministic_from_the_seed(name: str) -> None:
    first = _unfitted(name, seed=4).fit(make_tiny(), TRAIN)
    torch.rand(3)  # the global RNG does not matter
    second = _unfitted(name, seed=4).fit(make_tiny(), TRAIN)
    other = _unfitted(name, seed=5).fit(make_tiny(), TRAIN)
    assert first.fit_digest() == second.fit_digest() != other.fit_digest()
    images, labels = make_batch(3, seed=7)
    assert torch.equal(first(make_tiny(), images, labels), second(make_tiny(), images, labels))


@pytest.mark.parametrize("name", FITTED)
def test_fit_leaves_the_model_as_it_was(name: str) -> None:
    model = make_tiny().train()
    model.conv1.bias.requires_grad_(False)
    flags = {n: p.requires_grad for n, p in model.named_parameters()}
    weights = {n: p.detach().clone() for n, p in model.named_parameters()}
    _unfitted(name).fit(model, TRAIN)
    assert model.training
    assert {n: p.requires_grad for n, p in model.named_parameters()} == flags
    assert all(p.grad is None for p in model.parameters())
    assert all(torch.equal(p, weights[n]) for n, p in model.named_parameters())


@pytest.mark.parametrize("name", FITTED)
def test_save_load_round_trip(name: str, tmp_path: Path) -> None:
    attack = create_attack(name, seed=2)
    path = attack.save(tmp_path / "fitted.safetensors")
    sidecar = json.loads(sidecar_path(path).read_text())
    assert sidecar["attack"] == attack.describe()
    assert sidecar["fit_digest"] == attack.fit_digest()
    assert sidecar["fit"] == attack.fit_info
    images, labels = make_batch(2, seed=8)
    expected = attack(make_tiny(), images, labels, sample_ids=[3, 4])
    for loaded in (create_attack(name, seed=2).load(path), load_fitted(path)):
        assert loaded.fit_digest() == attack.fit_digest()
        assert loaded.fit_info == attack.fit_info
        assert torch.equal(loaded(make_tiny(), images, labels, sample_ids=[3, 4]), expected)
    fresh = _unfitted(name, seed=2).load(path)
    assert torch.equal(fresh(make_tiny(), images, labels, sample_ids=[3, 4]), expected)


@pytest.mark.parametrize("name", FITTED)
def test_load_refuses_another_attack_or_changed_files(name: str, tmp_path: Path) -> None:
    attack = create_attack(name, seed=2)
    path = attack.save(tmp_path / "fitted.safetensors")
    with pytest.raises(ConfigError, match=r"learnt by another attack: seed=2 \(here 3\)"):
        _unfitted(name, seed=3).load(path)
    with pytest.raises(ConfigError, match=r"steps=3 \(here 4\)"):
        ATTACKS.create(name, steps=4, seed=2).load(path)
    other = create_attack(name, seed=5).save(tmp_path / "other.safetensors")
    saved = path.read_bytes()
    path.write_bytes(other.read_bytes())  # the state of another save
    target = _unfitted(name, seed=2)
    with pytest.raises(ConfigError, match="fit_digest differs"):
        target.load(path)
    assert not target.is_fitted  # a failed load leaves the attack as it was
    path.write_bytes(saved)
    sidecar_path(path).write_text(sidecar_path(other).read_text().replace('"seed": 5', '"seed": 2'))
    with pytest.raises(ConfigError, match=r"fitted\.json of the fitted state .* does not match"):
        target.load(path)  # a hand-edited sidecar
    sidecar_path(path).unlink()
    with pytest.raises(ConfigError, match=r"Cannot read the sidecar .*fitted.json"):
        target.load(path)
    with pytest.raises(ConfigError, match=r"not to end in \.json"):
        attack.save(tmp_path / "fitted.json")


@pytest.mark.parametrize("name", FITTED)
def test_target_mask_at_apply_is_refused(name: str) -> None:
    attack = create_attack(name)
    images, labels = make_batch(2, seed=1)
    with pytest.raises(ConfigError, match="Got `target_mask` for the fitted attack"):
        attack(make_tiny(), images, labels, target_mask=labels)


def test_bad_batches() -> None:
    attack = _unfitted("universal", eps=0.03)
    with pytest.raises(ConfigError, match=r"`batches` to hold at least one .* but it is empty"):
        attack.fit(make_tiny(), [])
    with pytest.raises(ConfigError, match="a second pass over it is empty"):
        attack.fit(make_tiny(), iter(TRAIN), steps=3)
    with pytest.raises(ConfigError, match="a pair \\(images, labels\\), but batch 1 is a Tensor"):
        attack.fit(make_tiny(), [TRAIN[0][0]])  # type: ignore[list-item]
    images, labels = make_batch(2, seed=3)
    with pytest.raises(ConfigError, match=r"`labels` values in \[0, 3\).*but found \[7\]"):
        attack.fit(make_tiny(), [(images, labels.masked_fill(labels == 2, 7))])
    with pytest.raises(ConfigError, match="`steps` to be an int >= 1, but got 0"):
        attack.fit(make_tiny(), TRAIN, steps=0)
    with pytest.raises(ConfigError, match=r"`model` to be a torch\.nn\.Module"):
        attack.fit("model", TRAIN)  # type: ignore[arg-type]
    assert not attack.is_fitted


def test_failed_fit_keeps_the_earlier_state() -> None:
    attack = _unfitted("universal", eps=0.03).fit(make_tiny(), TRAIN)
    digest = attack.fit_digest()
    images, labels = make_batch(2, seed=3)
    bad = [TRAIN[0], (images, labels.masked_fill(labels == 2, 7))]  # the second step fails
    with pytest.raises(ConfigError, match="but found"):
        attack.fit(make_tiny(), bad)
    assert attack.fit_digest() == digest and attack.fit_info is not None


def test_targeted_fit_uses_the_goal() -> None:
    """A targeted fit ascends the loss to each batch's target (built from its labels), so
    it learns another perturbation than the untargeted fit from the same start."""
    attack = _unfitted("universal", target="obstacle-to-free", free_class=1)
    assert attack.targeted
    attack.fit(make_tiny(), TRAIN)
    untargeted = _unfitted("universal", eps=0.03).fit(make_tiny(), TRAIN)
    assert attack.fit_digest() != untargeted.fit_digest()


@pytest.mark.parametrize(
    "module", ["robustseg.attacks.fitted_files", "robustseg.attacks.universal"]
)
def test_docstring_examples(module: str) -> None:
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
