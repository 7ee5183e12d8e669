"""``patch-at``: adversarial training against a universal floor patch under EOT."""

from __future__ import annotations

import itertools
import json

import pytest
import torch
from torch import nn

from robustseg import ATTACKS, DATASETS, DEFENSES
from robustseg.defenses import PatchAdversarialTraining
from robustseg.engine import TrainConfig, build_model, evaluate, train
from robustseg.errors import ConfigError, UnknownNameError

# No dropout / drop-path: train-mode forwards are deterministic, so losses can be compared.
DETERMINISTIC = {"drop_path_rate": 0.0, "classifier_dropout_prob": 0.0}
FAST = {"area": 0.1, "lr": 0.05}


def data(split: str = "train", num_items: int = 4, size: int = 32, seed: int = 0) -> object:
    return DATASETS.create(
        "synthetic-indoor", split=split, image_size=size, num_items=num_items, seed=seed
    )


def batch(num_items: int = 4, size: int = 32) -> tuple[torch.Tensor, torch.Tensor]:
    dataset = data("train", num_items, size)
    items = [dataset[i] for i in range(num_items)]  # type: ignore[index]
    return torch.stack([x for x, _ in items]), torch.stack([y for _, y in items])


def tiny_model(seed: int = 0) -> nn.Module:
    return build_model(
        "segformer", variant="tiny", num_classes=2, config=DETERMINISTIC, seed=seed
    ).train()


def test_loss_is_finite_and_differentiable_to_the_model_only() -> None:
    images, labels = batch()
    model = tiny_model()
    defense = DEFENSES.create("patch-at", clean_weight=0.5, patch_steps=2, **FAST)
    loss, logs = defense.loss(model, images, labels, sample_ids=[0, 1, 2, 3])
    assert torch.isfinite(loss) and loss.requires_grad
    assert set(logs) == {"ce_clean", "ce_adv", "total"}
    assert logs["total"] == pytest.approx(0.5 * logs["ce_clean"] + 0.5 * logs["ce_adv"], rel=1e-5)
    # The patch's update wrote no parameter gradient and left every parameter trainable.
    assert all(p.grad is None and p.requires_grad for p in model.parameters())
    patch = defense.patch
    assert patch is not None and not patch.requires_grad and patch.grad is None
    assert patch.shape == (3, 10, 10)  # round(sqrt(0.1 * 32 * 32))
    loss.backward()
    grads = [p.grad for p in model.parameters()]
    assert any(g is not None and float(g.abs().sum()) > 0 for g in grads)
    assert defense.patch is not None and defense.patch.grad is None
    assert defense.updates == 2


def test_patch_steps_run_in_eval_mode_and_modes_are_restored() -> None:
    images, labels = batch(2)
    model = tiny_model()
    frozen = model.net.decode_head.batch_norm
    frozen.eval()
    calls = {"train": 0, "eval": 0}

    def count(module: nn.Module, _args: object) -> None:
        calls["train" if module.training else "eval"] += 1

    handle = model.register_forward_pre_hook(count)
    try:
        defense = DEFENSES.create("patch-at", patch_steps=3)
        defense.loss(model, images, labels, sample_ids=[0, 1])
    finally:
        handle.remove()
    assert calls == {"eval": 3, "train": 1}  # clean_weight 0: no clean forward
    assert model.training and not frozen.training


def test_the_patch_is_optimised_and_the_model_learns() -> None:
    images, labels = batch(4)
    model = tiny_model()
    defense = DEFENSES.create("patch-at", patch_steps=2, **FAST)
    optimizer = torch.optim.Adam(model.parameters(), lr=0.003)
    losses, patches = [], []
    for step in range(12):
        ids = [4 * step + i for i in range(4)]
        loss, logs = defense.loss(model, images, labels, sample_ids=ids)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(logs["ce_adv"])
        patches.append(defense.patch.clone())  # type: ignore[union-attr]
    # The patch is optimised: it moves at every update, not only at the first.
    moved = [float((b - a).abs().max()) for a, b in itertools.pairwise(patches)]
    assert min(moved) > 0, moved
    # The model learns the patched scenes.
    assert sum(losses[-3:]) < 0.7 * sum(losses[:3]), losses


def test_the_patch_attacks_the_model() -> None:
    """Against a fixed model, the patch steps raise the loss of the scenes with the patch
    (placed the same way each time): the patch-at patch is the ``patch`` attack's patch,
    optimised along training."""
    images, labels = batch(4)
    model = tiny_model().eval()
    defense = DEFENSES.create("patch-at", patch_steps=1, area=0.2, lr=0.05)
    losses = []
    for step in range(20):
        defense.adversarial(model, images, labels, sample_ids=[4 * step + i for i in range(4)])
        with torch.no_grad():
            placed = defense.patch_attack.place(images, labels, seed=0)
            losses.append(float(nn.functional.cross_entropy(model(placed), labels)))
    assert losses[-1] > losses[0], losses


def test_describe_is_complete_and_json() -> None:
    defense = DEFENSES.create("patch-at", area=0.02, goal="obstacle-to-free", rotation=30.0)
    described = defense.describe()
    json.dumps(described, allow_nan=False)
    assert described["area"] == 0.02 and described["goal"] == "obstacle-to-free"
    assert {"clean_weight", "patch_steps", "ignore_index"} <= set(described)
    attack = described["attack"]
    assert attack == defense.patch_attack.describe()
    assert (attack["area"], attack["target"], attack["rotation"]) == (
        0.02,
        "obstacle-to-free",
        30.0,
    )
    # Spelled out or by default: the same training; a changed parameter: another.
    explicit = DEFENSES.create(
        "patch-at", clean_weight=0, patch_steps=1, attack={"name": "patch", "area": 0.05}
    )
    assert explicit.describe() == DEFENSES.create("patch-at").describe()
    assert DEFENSES.create("patch-at", lr=0.1).describe() != explicit.describe()
    patch = ATTACKS.create("patch", area=0.03, seed=4)
    assert DEFENSES.create("patch-at", attack=patch).describe()["attack"] == patch.describe()


def _run(seed: int, steps: int = 2) -> tuple[list[float], torch.Tensor]:
    images, labels = batch(3)
    model = tiny_model()
    defense = DEFENSES.create("patch-at", seed=seed, **FAST)
    totals = []
    for step in range(steps):
        loss, _ = defense.loss(model, images, labels, sample_ids=[3 * step, 3 * step + 1, 7])
        totals.append(float(loss.detach()))
    return totals, defense.patch  # type: ignore[return-value]


def test_deterministic_under_the_seed() -> None:
    first, second, other = _run(0), _run(0), _run(1)
    assert first[0] == second[0]
    assert torch.equal(first[1], second[1])
    assert not torch.equal(first[1], other[1])
    # reset() forgets the patch: the next batch starts from the seed's initial patch again.
    images, labels = batch(3)
    defense = DEFENSES.create("patch-at", seed=0, **FAST)
    model = tiny_model()
    defense.loss(model, images, labels, sample_ids=[0, 1, 7])
    defense.reset()
    assert defense.patch is None and defense.updates == 0
    # (a fresh model: the train-mode forward moved the BatchNorm statistics of the first)
    loss, _ = defense.loss(tiny_model(), images, labels, sample_ids=[0, 1, 7])
    assert float(loss.detach()) == first[0][0]


def test_the_patch_follows_the_goal_and_the_model() -> None:
    images, labels = batch(3)

    def patch_after(goal: str, model_seed: int) -> torch.Tensor:
        defense = DEFENSES.create("patch-at", goal=goal, **FAST)
        defense.loss(tiny_model(model_seed), images, labels, sample_ids=[0, 1, 2])
        return defense.patch  # type: ignore[return-value]

    untargeted = patch_after("untargeted", 0)
    assert torch.equal(untargeted, patch_after("untargeted", 0))
    assert not torch.equal(untargeted, patch_after("obstacle-to-free", 0))
    assert not torch.equal(untargeted, patch_after("untargeted", 1))


def test_placement_per_image_does_not_depend_on_batch_mates() -> None:
    images, labels = batch(3)
    model = tiny_model()
    pair = DEFENSES.create("patch-at", patch_steps=0, **FAST)
    alone = DEFENSES.create("patch-at", patch_steps=0, **FAST)
    adv_pair = pair.adversarial(model, images, labels, sample_ids=[5, 9, 2])
    adv_alone = alone.adversarial(model, images[1:2], labels[1:2], sample_ids=[9])
    assert torch.allclose(adv_pair[1:2], adv_alone, atol=1e-6)
    assert not torch.equal(adv_pair[1], images[1])  # the patch is there


def test_bad_arguments_are_named() -> None:
    cases: list[tuple[dict[str, object], str]] = [
        ({"clean_weight": 1.5}, "clean_weight"),
        ({"patch_steps": -1}, "patch_steps"),
        ({"patch_steps": 1.5}, "patch_steps"),
        ({"area": 1.5}, "area"),
        ({"area": 0.0}, "area"),
        ({"attack": "pgd"}, "'patch'"),
        ({"attack": {"name": "fgsm", "eps": 0.01}}, "'patch'"),
        ({"attack": 3}, "attack"),
        ({"attack": {"name": "patch", "area": 0.1}, "area": 0.2}, "area"),
        ({"attack": {"name": "patch", "rotation": 5.0}, "rotation": 6.0}, "rotation"),
        (
            {"attack": {"name": "patch", "target": "free-to-obstacle"}, "goal": "obstacle-to-free"},
            "goal",
        ),
        ({"attack": ATTACKS.create("patch"), "area": 0.1}, "area"),
        ({"rotaton": 5.0}, "rotation"),
        ({"placement": "ceiling"}, "placement"),
    ]
    for kwargs, named in cases:
        with pytest.raises(ConfigError, match=named):
            DEFENSES.create("patch-at", **kwargs)
    with pytest.raises(UnknownNameError, match="obstacle-to-free"):
        DEFENSES.create("patch-at", goal="obstacle2free")


def test_bad_batches_are_named() -> None:
    model = tiny_model()
    defense = DEFENSES.create("patch-at")
    images, labels = batch(2)
    with pytest.raises(ConfigError, match="sample_ids"):
        defense.loss(model, images, labels, sample_ids=[0])
    defense.loss(model, images, labels, sample_ids=[0, 1])
    bigger, bigger_labels = batch(2, size=48)
    with pytest.raises(ConfigError, match="one size"):
        defense.loss(model, bigger, bigger_labels, sample_ids=[0, 1])
    # A fixed side in pixels serves several image sizes.
    fixed = DEFENSES.create("patch-at", patch_size=6)
    fixed.loss(model, images, labels, sample_ids=[0, 1])
    loss, _ = fixed.loss(model, bigger, bigger_labels, sample_ids=[0, 1])
    assert torch.isfinite(loss)


def test_placed_anywhere_the_covered_pixels_do_not_count() -> None:
    images, labels = batch(2)
    model = tiny_model()
    defense = DEFENSES.create("patch-at", placement="anywhere", patch_steps=0, area=0.2)
    adv = defense.adversarial(model, images, labels, sample_ids=[0, 1])
    assert isinstance(defense, PatchAdversarialTraining)
    hidden = defense._labels
    assert hidden is not None
    covered = hidden == 255
    assert int(covered.sum()) > 0 and bool((adv != images).any(1)[covered].all())


def test_trains_in_the_engine_and_is_evaluated_under_the_patch() -> None:
    train_set, test_set = data("train", 8), data("test", 4)
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    config = TrainConfig(epochs=1, batch_size=4, lr=0.05, seed=0, progress=False)
    result = train(model, DEFENSES.create("patch-at", **FAST), train_set, config=config)
    assert result.epochs_completed == 1
    assert all(k in result.history[0]["train"] for k in ("ce_adv", "total"))
    attack = ATTACKS.create("patch", area=0.1, steps=4)
    loader = torch.utils.data.DataLoader(train_set, batch_size=4)  # type: ignore[arg-type]
    attack.fit(model, loader)
    clean = evaluate(model, test_set, batch_size=4, device="cpu")
    patched = evaluate(model, test_set, attack=attack, batch_size=4, device="cpu")
    assert patched.n_images == clean.n_images == 4
    assert 0.0 <= patched.miou <= 1.0
    assert attack.skipped < patched.n_images  # the patch was placed on the test scenes
