"""What an attack declares for the bench (robustseg.attacks.traits), and create_attack.

A plugin attack registered in a scope declares its attributes and the bench (families,
diagnostics, sanity checks, strong) treats it by them; one without them gets the
documented defaults of :class:`~robustseg.attacks.Attack`.
"""

from __future__ import annotations

import doctest
import importlib
from collections.abc import Iterator
from typing import Any

import pytest
import torch

from robustseg import ATTACKS, DATASETS
from robustseg.attacks import Attack, create_attack
from robustseg.attacks.traits import (
    declared,
    is_fitted,
    iterations_per_image,
    reference_attack,
    strong_entries,
    threat_family,
)
from robustseg.bench.config import BenchConfig, ComponentSpec
from robustseg.bench.diagnostics import doubled
from robustseg.bench.families import attack_family
from robustseg.bench.sanity import iterations
from robustseg.bench.strong import strong_attacks
from robustseg.errors import ConfigError


class _Identity(Attack):
    """Returns the images (a stand-in for a plugin's attack)."""

    def _perturb(self, forward: Any, images: Any, labels: Any, rng: Any) -> Any:
        return images.clone()


class Declaring(_Identity):
    """A plugin attack that declares what the bench needs."""

    name = "plugin-declaring"
    iteration_argument = "rounds"
    strength_rank = 10
    strong_min_classes = 2
    takes_strong_steps = True

    def __init__(self, *, rounds: int = 7, **common: Any) -> None:
        super().__init__(**common)
        self.rounds = rounds

    def _parameters(self) -> dict[str, Any]:
        return {"rounds": self.rounds}


class Silent(_Identity):
    """A plugin attack that declares nothing: it gets Attack's defaults."""

    name = "plugin-silent"

    def __init__(self, *, steps: int = 4, **common: Any) -> None:
        super().__init__(**common)
        self.steps = steps

    def _parameters(self) -> dict[str, Any]:
        return {"steps": self.steps}


class WrongFamily(_Identity):
    """Declares a family the bench does not know."""

    name = "plugin-wrong-family"
    threat_family = "teleport"


@pytest.fixture
def plugins() -> Iterator[None]:
    with ATTACKS.scope():
        for cls in (Declaring, Silent, WrongFamily):
            ATTACKS.register(cls.name, obj=cls, description=cls.__doc__ or "")
        attack_family.cache_clear()
        yield
    attack_family.cache_clear()


@pytest.mark.usefixtures("plugins")
def test_a_declaring_plugin_is_treated_by_its_attributes() -> None:
    name = Declaring.name
    assert threat_family(name) == attack_family(name) == "lp" and not is_fitted(name)
    assert iterations({"name": name, "args": {}}) == 7  # the signature's default
    assert iterations({"name": name, "args": {"rounds": 3}}) == 3
    specs = [ComponentSpec("sea"), ComponentSpec(name)]
    assert reference_attack(specs) is specs[1]  # rank 10 beats sea's 6
    twice = doubled(specs[1], 0.01, 0)
    assert twice == ComponentSpec(name, {"rounds": 14}, f"{name} x2")
    assert strong_entries(2)[:2] == [name, "sea"]  # strongest first
    added = strong_attacks(BenchConfig(strong=True, strong_steps=5), 2)
    assert ComponentSpec(name, {"rounds": 5}) in added
    assert ComponentSpec("sea", {"steps": 5}) in added


@pytest.mark.usefixtures("plugins")
def test_an_attack_without_attributes_gets_the_documented_defaults() -> None:
    name = Silent.name
    assert attack_family(name) == "lp"
    assert declared(name, "strength_rank") == 0 and declared(name, "min_classes") == 2
    assert iterations({"name": name, "args": {}}) is None  # not compared by the sanity checks
    assert doubled(ComponentSpec(name), 0.01, 0) is None  # no more-iterations probe
    pgd = ComponentSpec("pgd")
    assert reference_attack([ComponentSpec(name), pgd]) is pgd
    silent = ComponentSpec(name)
    assert reference_attack([silent]) is silent  # no ranked attack: the first listed
    assert name not in strong_entries(100)


@pytest.mark.usefixtures("plugins")
def test_an_unknown_family_is_refused_naming_the_attack() -> None:
    with pytest.raises(ConfigError, match=r"plugin-wrong-family.*'teleport'"):
        attack_family(WrongFamily.name)


def test_built_in_declarations() -> None:
    assert [threat_family(n) for n in ("pgd", "universal", "patch")] == ["lp", "universal", "patch"]
    assert iterations_per_image("fgsm", {}) == 1 and iterations_per_image("bim", {}) == 10
    assert iterations_per_image("universal", {"steps": 5}) is None  # fit steps, not per image
    assert declared("random-search", "gradient_free") and declared("sea", "takes_strong_steps")
    assert declared("advlib:alma_prox", "min_classes") == 3
    assert declared("ta:PGD", "requires") == "torchattacks"


def _data() -> Any:
    return DATASETS.create("synthetic-indoor", split="test", image_size=32, num_items=1)


def test_create_attack_takes_every_spec_form() -> None:
    data = _data()
    for spec in ("pgd", {"name": "pgd"}, ComponentSpec("pgd")):
        attack = create_attack(spec, eps=0.02, data=data, seed=4)
        assert (attack.name, attack.eps, attack.seed) == ("pgd", 0.02, 4)
        assert (attack.ignore_index, attack.free_class) == (data.ignore_index, data.free_class)
    assert create_attack({"name": "pgd", "seed": 9}, seed=4).seed == 9  # the spec's own wins
    assert create_attack(ComponentSpec("pgd", {"eps": 0.1}), eps=0.03).eps == 0.03  # eps wins
    patch = create_attack("patch", eps=0.03, area=0.1)  # a patch fixes its eps
    assert patch.eps == 1.0 and patch.area == 0.1
    made = create_attack("fgsm")
    assert create_attack(made) is made


def test_create_attack_refuses_bad_specs() -> None:
    with pytest.raises(ConfigError, match="contain 'name'"):
        create_attack({"eps": 0.01})
    with pytest.raises(ConfigError, match="but got int"):
        create_attack(3)
    with pytest.raises(ConfigError, match=r"\['eps'\] with an attack object 'fgsm'"):
        create_attack(create_attack("fgsm"), eps=0.01)


def test_a_created_attack_runs() -> None:
    data = _data()
    image, mask = data[0]
    model = torch.nn.Conv2d(3, 2, 1).double()
    attack = create_attack({"name": "fgsm"}, eps=0.01, data=data)
    adv = attack(model, image[None].double(), mask[None])
    assert float((adv - image[None].double()).abs().max()) <= 0.01 + 1e-9


@pytest.mark.parametrize(
    "module", ["robustseg.attacks.traits", "robustseg.attacks.creation", "robustseg.attacks.base"]
)
def test_docstring_examples(module: str) -> None:
    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
