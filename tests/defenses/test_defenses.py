"""Defenses: the contract (robustseg.testing.contract_defenses) over every DEFENSES entry,
plugins too, and each objective's maths."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch
from torch import nn

from robustseg import DATASETS, DEFENSES
from robustseg.attacks.checks import check_sample_ids
from robustseg.defenses import Defense, MixedAdversarialTraining
from robustseg.engine import build_model
from robustseg.errors import ConfigError, UnknownNameError
from robustseg.seeding import RandomSource
from robustseg.testing.contract_defenses import *  # noqa: F403  (the contract's tests)
from robustseg.testing.contract_defenses import ALL, TRAINING

FAST_ATTACK = {"name": "pgd", "eps": 0.03, "steps": 2, "seed": 0}
# No dropout / drop-path: train-mode forwards are deterministic, so losses can be compared.
DETERMINISTIC = {"drop_path_rate": 0.0, "classifier_dropout_prob": 0.0}


@pytest.fixture(scope="module")
def batch() -> tuple[torch.Tensor, torch.Tensor]:
    data = DATASETS.create("synthetic-indoor", split="test", image_size=32, num_items=3, seed=3)
    images = torch.stack([data[i][0] for i in range(3)])
    labels = torch.stack([data[i][1] for i in range(3)])
    labels[0, :4, :4] = 255  # some ignored pixels
    return images, labels


def tiny_model(seed: int = 0) -> nn.Module:
    return build_model(
        "segformer", variant="tiny", num_classes=2, config=DETERMINISTIC, seed=seed
    ).train()


class ForwardCounter:
    """Counts forward calls of the top module made in train mode (the loss passes)."""

    def __init__(self, model: nn.Module) -> None:
        self.train_calls = 0
        self.eval_calls = 0
        self.handle = model.register_forward_pre_hook(self._hook)

    def _hook(self, module: nn.Module, _args: object) -> None:
        if module.training:
            self.train_calls += 1
        else:
            self.eval_calls += 1

    def close(self) -> None:
        self.handle.remove()


@pytest.fixture
def counted() -> Iterator[tuple[nn.Module, ForwardCounter]]:
    model = tiny_model()
    counter = ForwardCounter(model)
    yield model, counter
    counter.close()


def test_builtins_are_registered() -> None:
    assert {"none", "at", "mixed-at", "hidden-at", "as-is"} <= set(ALL)
    assert "as-is" not in TRAINING and {"none", "at", "mixed-at", "hidden-at"} <= set(TRAINING)


def test_as_is_has_no_loss(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    images, labels = batch
    defense = DEFENSES.create("as-is", attack={"name": "pgd", "steps": 1})
    assert defense.attack is None and not defense.uses_attack and not defense.trains
    assert defense.describe() == {"name": "as-is", "attack": None}
    with pytest.raises(ConfigError, match="'as-is' has no training loss") as info:
        defense.loss(tiny_model(), images, labels)
    assert "prepare_as_is" in (info.value.hint or "")
    with pytest.raises(ConfigError, match="Unknown argument `lam` for defense 'as-is'"):
        DEFENSES.create("as-is", lam=1.0)


@pytest.mark.parametrize("name", ["at", "mixed-at", "hidden-at"])
def test_adversarial_terms_logged(name: str, batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    images, labels = batch
    _, logs = DEFENSES.create(name, attack=FAST_ATTACK).loss(tiny_model(), images, labels)
    assert "ce_adv" in logs
    if name != "at":
        assert "ce_clean" in logs
    if name == "hidden-at":
        assert "hidden" in logs and any(k.startswith("hidden/") for k in logs)


def test_default_attack_is_pgd_linf_001() -> None:
    attack = DEFENSES.create("at").describe()["attack"]
    assert attack["name"] == "pgd"
    assert attack["norm"] == "linf"
    assert attack["eps"] == pytest.approx(0.01)
    assert attack["steps"] == 3
    assert DEFENSES.create("none").describe()["attack"] is None


def test_attack_specs() -> None:
    from robustseg import ATTACKS

    by_name = DEFENSES.create("at", attack="fgsm").describe()["attack"]
    assert by_name["name"] == "fgsm"
    obj = ATTACKS.create("pgd", eps=0.02, steps=1)
    assert DEFENSES.create("mixed-at", attack=obj).attack is obj
    with pytest.raises(ConfigError, match="'name'"):
        DEFENSES.create("at", attack={"eps": 0.01})
    with pytest.raises(UnknownNameError, match="Did you mean 'pgd'"):
        DEFENSES.create("at", attack="pdg")
    with pytest.raises(ConfigError, match="attack"):
        DEFENSES.create("at", attack=3)


def test_attack_runs_in_eval_mode(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    images, labels = batch
    model = tiny_model()
    seen: list[bool] = []
    handle = model.register_forward_pre_hook(lambda m, _a: seen.append(m.training))
    DEFENSES.create("at", attack=FAST_ATTACK).loss(model, images, labels)
    handle.remove()
    # The attack's forwards (eval) come first, then the single loss forward (train).
    assert seen[-1] is True
    assert seen[:-1] and not any(seen[:-1])


def test_forward_passes_per_step(
    counted: tuple[nn.Module, ForwardCounter], batch: tuple[torch.Tensor, torch.Tensor]
) -> None:
    model, counter = counted
    images, labels = batch
    expected = {
        "none": ({}, 1),
        "at": ({"attack": FAST_ATTACK}, 1),
        "mixed-at": ({"attack": FAST_ATTACK}, 2),
        "hidden-at": ({"attack": FAST_ATTACK, "layers": ["encoder.*", "decoder"]}, 2),
    }
    for name, (kwargs, forwards) in expected.items():
        counter.train_calls = 0
        DEFENSES.create(name, **kwargs).loss(model, images, labels)
        assert counter.train_calls == forwards, name
    # base="adv" still needs the clean pass for its features: one more than `at`.
    counter.train_calls = 0
    DEFENSES.create("hidden-at", base="adv", attack=FAST_ATTACK).loss(model, images, labels)
    assert counter.train_calls == 2


def loss_on_fresh_model(
    name: str, batch: tuple[torch.Tensor, torch.Tensor], **kwargs: object
) -> tuple[torch.Tensor, dict[str, float]]:
    # A fresh model each time: a train-mode forward updates BatchNorm running statistics,
    # which the next eval-mode attack would see.
    images, labels = batch
    return DEFENSES.create(name, **kwargs).loss(tiny_model(), images, labels, sample_ids=[4, 5, 6])


def test_mixed_at_interpolates_none_and_at(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    none, _ = loss_on_fresh_model("none", batch)
    at, _ = loss_on_fresh_model("at", batch, attack=FAST_ATTACK)
    w1, _ = loss_on_fresh_model("mixed-at", batch, clean_weight=1.0, attack=FAST_ATTACK)
    w0, _ = loss_on_fresh_model("mixed-at", batch, clean_weight=0.0, attack=FAST_ATTACK)
    half, logs = loss_on_fresh_model("mixed-at", batch, attack=FAST_ATTACK)
    none, at, w1, w0, half = (float(v.detach()) for v in (none, at, w1, w0, half))
    assert w1 == pytest.approx(none, rel=1e-6)
    assert w0 == pytest.approx(at, rel=1e-6)
    assert half == pytest.approx(0.5 * none + 0.5 * at, rel=1e-6)
    assert logs["ce_adv"] > logs["ce_clean"]  # the attack does increase the loss


def test_hidden_at_with_lambda_zero_is_mixed_at(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    mixed, _ = loss_on_fresh_model("mixed-at", batch, attack=FAST_ATTACK)
    hidden, logs = loss_on_fresh_model("hidden-at", batch, lam=0.0, attack=FAST_ATTACK)
    assert float(hidden.detach()) == pytest.approx(float(mixed.detach()), rel=1e-6)
    assert logs["hidden"] > 0
    adv_only, _ = loss_on_fresh_model("hidden-at", batch, lam=0.0, base="adv", attack=FAST_ATTACK)
    at, _ = loss_on_fresh_model("at", batch, attack=FAST_ATTACK)
    assert float(adv_only.detach()) == pytest.approx(float(at.detach()), rel=1e-6)


def test_hidden_term_depends_on_layers_and_distance(
    batch: tuple[torch.Tensor, torch.Tensor],
) -> None:
    images, labels = batch
    model = tiny_model()

    def hidden(**kwargs: object) -> float:
        defense = DEFENSES.create("hidden-at", attack=FAST_ATTACK, **kwargs)
        return defense.loss(model, images, labels)[1]["hidden"]

    values = {
        "stage1-mse": hidden(layers="encoder.stage1"),
        "stage4-mse": hidden(layers="encoder.stage4"),
        "decoder-mse": hidden(layers="decoder"),
        "stage4-cosine": hidden(layers="encoder.stage4", distance="cosine"),
        "stage4-kl": hidden(layers="encoder.stage4", distance="kl"),
        "stage4-l1": hidden(layers="encoder.stage4", distance="l1"),
    }
    assert all(v > 0 for v in values.values()), values
    assert len({round(v, 6) for v in values.values()}) == len(values), values
    # Weights: total = sum_l w_l * d_l; the last matching entry's weight wins.
    both = DEFENSES.create(
        "hidden-at",
        attack=FAST_ATTACK,
        layers={"encoder.*": 1.0, "encoder.stage4": 3.0},
    ).loss(model, images, labels)[1]
    stages = {k: v for k, v in both.items() if k.startswith("hidden/")}
    assert len(stages) == 4
    weighted = sum(stages.values()) + 2.0 * stages["hidden/encoder.stage4"]
    assert both["hidden"] == pytest.approx(weighted, rel=1e-5)


def test_lambda_scales_the_hidden_term(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    one = loss_on_fresh_model("hidden-at", batch, lam=1.0, attack=FAST_ATTACK)[1]
    ten = loss_on_fresh_model("hidden-at", batch, lam=10.0, attack=FAST_ATTACK)[1]
    base = 0.5 * one["ce_clean"] + 0.5 * one["ce_adv"]
    assert ten["hidden"] == pytest.approx(one["hidden"], rel=1e-6)
    assert one["total"] == pytest.approx(base + one["hidden"], rel=1e-5)
    assert ten["total"] == pytest.approx(base + 10 * one["hidden"], rel=1e-5)
    adv = loss_on_fresh_model("hidden-at", batch, lam=2.0, base="adv", attack=FAST_ATTACK)[1]
    assert adv["total"] == pytest.approx(adv["ce_adv"] + 2 * adv["hidden"], rel=1e-5)


def test_detach_clean_changes_gradients_not_value(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    images, labels = batch
    grads = []
    values = []
    for detach in (False, True):
        model = tiny_model()
        loss, _ = DEFENSES.create(
            "hidden-at", detach_clean=detach, lam=5.0, attack=FAST_ATTACK
        ).loss(model, images, labels)
        loss.backward()
        values.append(float(loss.detach()))
        grads.append(
            torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
        )
    assert values[0] == pytest.approx(values[1], rel=1e-6)
    assert not torch.allclose(grads[0], grads[1])


def test_callable_distance(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    images, labels = batch

    def max_abs(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return (a - b).abs().amax()

    defense = DEFENSES.create("hidden-at", distance=max_abs, attack=FAST_ATTACK)
    _, logs = defense.loss(tiny_model(), images, labels)
    assert logs["hidden"] > 0
    assert defense.describe()["distance"]["callable"].endswith("max_abs")
    with pytest.raises(ConfigError, match="distance_kwargs"):
        DEFENSES.create("hidden-at", distance=max_abs, distance_kwargs={"temperature": 2.0})


def test_distance_kwargs_reach_the_distance() -> None:
    defense = DEFENSES.create("hidden-at", distance="kl", distance_kwargs={"temperature": 2.0})
    assert defense.describe()["distance"] == {"name": "kl", "temperature": 2.0}


def test_hidden_loss_falls_during_training(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    images, labels = batch
    torch.manual_seed(0)

    def train_and_measure(lam: float) -> tuple[float, float]:
        model = tiny_model(seed=1)
        defense = DEFENSES.create("hidden-at", lam=lam, layers="encoder.stage4", attack=FAST_ATTACK)
        optimizer = torch.optim.SGD(model.parameters(), lr=0.05, momentum=0.9)
        hidden = []
        for _ in range(12):
            loss, logs = defense.loss(model, images, labels, sample_ids=[0, 1, 2])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            hidden.append(logs["hidden"])
        return sum(hidden[:3]) / 3, sum(hidden[-3:]) / 3

    first, last = train_and_measure(lam=1.0)
    assert last < 0.5 * first, (first, last)
    # The hidden term is what falls: without it (lam = 0) the features stay further apart.
    _, last_without = train_and_measure(lam=0.0)
    assert last < last_without, (last, last_without)


def test_bad_arguments() -> None:
    with pytest.raises(ConfigError, match="`lam`"):
        DEFENSES.create("hidden-at", lam=-0.1)
    with pytest.raises(ConfigError, match="`lam`"):
        DEFENSES.create("hidden-at", lam=float("nan"))
    with pytest.raises(UnknownNameError, match="Did you mean 'cosine'"):
        DEFENSES.create("hidden-at", distance="cosin")
    with pytest.raises(ConfigError, match="`base`"):
        DEFENSES.create("hidden-at", base="clean")
    with pytest.raises(ConfigError, match="`clean_weight`"):
        DEFENSES.create("mixed-at", clean_weight=1.5)
    with pytest.raises(ConfigError, match="layers"):
        DEFENSES.create("hidden-at", layers={"encoder.stage4": -1.0})
    with pytest.raises(ConfigError, match="at least one layer"):
        DEFENSES.create("hidden-at", layers=[])
    with pytest.raises(ConfigError, match="`detach_clean` to be a bool"):
        DEFENSES.create("hidden-at", detach_clean="nope")
    with pytest.raises(ConfigError, match="`detach_clean` to be a bool"):
        DEFENSES.create("hidden-at", detach_clean=2)
    with pytest.raises(ConfigError, match="`ignore_index` to be an int"):
        DEFENSES.create("none", ignore_index=255.0)
    with pytest.raises(ConfigError, match=r"`lam` to be a finite float >= 0, but got '1'"):
        DEFENSES.create("hidden-at", lam="1")
    with pytest.raises(ConfigError, match="Unknown argument `lamda`"):
        DEFENSES.create("hidden-at", lamda=1.0)


def test_unknown_layer_lists_the_available_ones(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    images, labels = batch
    model = tiny_model()
    defense = DEFENSES.create("hidden-at", layers="encoder.stage9", attack=FAST_ATTACK)
    with pytest.raises(ConfigError, match=r"encoder\.stage9") as info:
        defense.check_model(model)
    assert "encoder.stage1" in str(info.value.hint)
    with pytest.raises(ConfigError, match=r"encoder\.stage9"):
        defense.loss(model, images, labels)
    with pytest.raises(ConfigError, match="forward_features"):
        DEFENSES.create("hidden-at").check_model(nn.Conv2d(3, 2, 1))


def test_batch_checks(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    images, labels = batch
    with pytest.raises(ConfigError, match="labels"):
        DEFENSES.create("none").loss(tiny_model(), images, labels[:2])


@pytest.mark.parametrize(("text", "value"), [("no", False), ("false", False), ("yes", True)])
def test_string_booleans_are_parsed_strictly(text: str, value: bool) -> None:
    """``--defense-arg detach_clean=no`` arrives as text: it must mean False, not True."""
    defense = DEFENSES.create("hidden-at", detach_clean=text)
    assert defense.detach_clean is value and defense.describe()["detach_clean"] is value


def test_describe_is_resolved_not_as_typed() -> None:
    from robustseg import ATTACKS

    # Spelling a default out, or leaving it to the default, is the same training ...
    implicit = DEFENSES.create("hidden-at").describe()
    explicit = DEFENSES.create(
        "hidden-at", lam=1.0, base="mixed", detach_clean="true", distance="mse", attack=None
    ).describe()
    assert implicit == explicit
    # ... and the training attack is described with its own defaults (alpha, seed, ...).
    attack = implicit["attack"]
    assert (
        attack == ATTACKS.create("pgd", eps=0.01, norm="linf", steps=3, alpha=0.025 / 3).describe()
    )
    assert {"alpha", "seed", "restarts", "random_start"} <= set(attack)
    assert implicit["distance"] == {"name": "mse"}

    # A changed default changes the description (so the bench trains again).
    class Softer(MixedAdversarialTraining):
        def __init__(self, **kwargs: object) -> None:
            super().__init__(**{"clean_weight": 0.7, **kwargs})  # type: ignore[arg-type]

    softer = Softer()
    softer.name = "mixed-at"
    assert softer.describe() != DEFENSES.create("mixed-at").describe()
    assert softer.describe()["clean_weight"] == 0.7
    fgsm = DEFENSES.create("at", attack={"name": "fgsm", "eps": 0.02}).describe()["attack"]
    assert fgsm == ATTACKS.create("fgsm", eps=0.02).describe()


# --------------------------------------------------------------------------- the template
class ScaledCE(Defense):
    """A plugin-style defense that implements only ``objective``."""

    name = "scaled-ce"
    uses_attack = False

    def objective(
        self,
        model: nn.Module,
        images: torch.Tensor,
        labels: torch.Tensor,
        adv: torch.Tensor,
        *,
        sample_ids: object = None,
    ) -> dict[str, torch.Tensor]:
        self.seen = (model.training, adv is images)
        self.ids = sample_ids
        ce = self.ce(model(images), labels)
        return {"ce_clean": ce, "total": 2 * ce}


class NoisyCE(Defense):
    """A plugin-style defense that seeds Gaussian noise per image from ``sample_ids``."""

    name = "noisy-ce"
    uses_attack = False

    def objective(
        self,
        model: nn.Module,
        images: torch.Tensor,
        labels: torch.Tensor,
        adv: torch.Tensor,
        *,
        sample_ids: object = None,
    ) -> dict[str, torch.Tensor]:
        ids = check_sample_ids(sample_ids, images.shape[0])
        noise = RandomSource(0, ids, images.device).normal_(torch.empty_like(images))
        self.noisy = (images + 0.05 * noise).clamp(0, 1)
        ce = self.ce(model(self.noisy), labels)
        return {"ce_noisy": ce, "total": ce}


def test_objective_is_all_a_defense_needs(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    images, labels = batch
    model = tiny_model().eval()
    defense = ScaledCE()
    loss, logs = defense.loss(model, images, labels)
    assert defense.seen == (True, True)  # train mode inside; the clean images as `adv`
    assert defense.ids is None
    defense.loss(model, images, labels, sample_ids=[3, 4, 5])
    assert defense.ids == [3, 4, 5]  # objective receives the batch's sample ids
    assert not model.training  # mode restored
    assert logs["total"] == pytest.approx(2 * logs["ce_clean"], rel=1e-6)
    assert float(loss.detach()) == pytest.approx(logs["total"], rel=1e-6)
    with pytest.raises(ConfigError, match="labels"):
        defense.loss(model, images, labels[:1])


def test_objective_seeds_noise_per_image_from_sample_ids(
    batch: tuple[torch.Tensor, torch.Tensor],
) -> None:
    """No defense needs to override ``loss`` to draw per-image noise."""
    images, labels = batch
    model = tiny_model()
    defense = NoisyCE()
    defense.loss(model, images, labels, sample_ids=[7, 8, 9])
    pair = defense.noisy
    defense.loss(model, images[1:2], labels[1:2], sample_ids=[8])
    assert torch.equal(pair[1:2], defense.noisy)
    assert "loss" not in vars(NoisyCE)


def test_mode_helpers_restore_every_submodule() -> None:
    model = tiny_model()
    frozen = model.net.decode_head.batch_norm
    frozen.eval()
    with Defense.eval_mode(model):
        assert not any(m.training for m in model.modules())
    assert model.training and not frozen.training
    model.eval()
    with Defense.train_mode(model):
        assert model.training and frozen.training
    assert not any(m.training for m in model.modules())
