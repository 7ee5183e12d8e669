"""The adversarial floor patch (``patch``): input checks, placement, EOT, fitting, output."""

from __future__ import annotations

import functools
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from attack_helpers import make_tiny
from PIL import Image

from robustseg import ATTACKS, DATASETS, DEFENSES, MODELS, engine
from robustseg.attacks import _eot
from robustseg.attacks._printable import PRINTABLE_RANGE
from robustseg.attacks.patch import INSTALL_HINT
from robustseg.errors import ConfigError, MissingDependencyError, UnknownNameError
from robustseg.seeding import RandomSource

FREE = 1
SIZE = 32


def _scenes(batch: int = 4, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Images and labels: obstacle (0) on top, free (1) below row 14, with an obstacle block."""
    gen = torch.Generator().manual_seed(seed)
    images = torch.rand(batch, 3, SIZE, SIZE, generator=gen)
    labels = torch.zeros(batch, SIZE, SIZE, dtype=torch.long)
    labels[:, 14:, :] = FREE
    labels[:, 20:26, 10:18] = 0
    labels[:, :2, :2] = 255
    return images, labels


def _fitted(**kwargs: Any) -> Any:
    attack = ATTACKS.create("patch", **{"area": 0.05, "steps": 2, **kwargs})
    return attack.fit(make_tiny(num_classes=2), [_scenes(seed=5)])


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("area", [0.0, 1.0, -0.1, 1.5, "big", True])
def test_area_outside_open_interval_refused(area: Any) -> None:
    with pytest.raises(ConfigError, match="`area`"):
        ATTACKS.create("patch", area=area)


def test_patch_larger_than_image_refused() -> None:
    attack = ATTACKS.create("patch", patch_size=SIZE + 1, steps=1)
    with pytest.raises(ConfigError, match="fit the image"):
        attack.fit(make_tiny(num_classes=2), [_scenes()])
    wide = ATTACKS.create("patch", area=0.9, steps=1)  # side 43 px > 32 px height
    images, labels = _scenes()
    wide_images = torch.cat([images, images[..., :25]], dim=-1)
    wide_labels = torch.cat([labels, labels[..., :25]], dim=-1)
    with pytest.raises(ConfigError, match=r"area=0\.9"):
        wide.fit(make_tiny(num_classes=2), [(wide_images, wide_labels)])


def test_unknown_goal_placement_and_fixed_eps_refused() -> None:
    with pytest.raises(ConfigError, match="Did you mean 'obstacle-to-free'"):
        ATTACKS.create("patch", target="obstacle-to-fre")
    with pytest.raises(UnknownNameError, match="anywhere"):
        ATTACKS.create("patch", placement="anywher")
    with pytest.raises(UnknownNameError, match="no_free_space"):
        ATTACKS.create("patch", no_free_space="drop")
    with pytest.raises(ConfigError, match="both"):
        ATTACKS.create("patch", area=0.1, patch_size=5)
    with pytest.raises(ConfigError, match="eps"):
        ATTACKS.create("patch", eps=0.03)
    with pytest.raises(ConfigError, match="needs a target goal"):
        ATTACKS.create("patch", targeted=True)
    with pytest.raises(ConfigError, match="goal name, but got a mask"):
        ATTACKS.create("patch", target=torch.zeros(1, SIZE, SIZE, dtype=torch.long))


def test_kornia_missing_gives_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "kornia", None)
    with pytest.raises(MissingDependencyError, match="kornia") as info:
        ATTACKS.create("patch", area=0.05)
    assert info.value.hint == INSTALL_HINT == "pip install 'robustseg[patch]'"


def test_kornia_is_imported_lazily() -> None:
    code = (
        "import sys; from robustseg import ATTACKS; import robustseg.attacks.patch; "
        "assert 'patch' in ATTACKS.list(); ATTACKS.create('pgd'); "
        "print('kornia' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "False"


def test_unfitted_patch_refused() -> None:
    images, labels = _scenes()
    attack = ATTACKS.create("patch")
    with pytest.raises(ConfigError, match="no learnt state"):
        attack(make_tiny(num_classes=2), images, labels)
    with pytest.raises(ConfigError, match="no learnt state"):
        attack.save_patch("unused.png")


# ---------------------------------------------------------------------------- placement
def test_patch_only_inside_free_space() -> None:
    images, labels = _scenes(batch=8)
    attack = _fitted(area=0.1)
    assert attack.mean_coverage != attack.mean_coverage  # NaN: not placed yet
    adv = attack(make_tiny(num_classes=2), images, labels, sample_ids=list(range(8)))
    changed = (adv != images).any(dim=1)
    assert int(changed.sum()) > 8 * 20  # every image got its patch
    assert not bool((changed & (labels != FREE)).any())
    assert 0.0 < attack.mean_coverage <= 0.1 * 1.1**2  # at most the area, scaled
    assert attack.mean_coverage <= float(changed.float().mean())  # blur edges change more
    anywhere = _fitted(area=0.1, placement="anywhere")
    adv = anywhere(make_tiny(num_classes=2), images, labels, sample_ids=list(range(8)))
    assert bool(((adv != images).any(dim=1) & (labels != FREE)).any())


def test_image_without_free_space_skipped_and_counted() -> None:
    images, labels = _scenes(batch=3)
    labels[1] = 0  # no free space in image 1
    attack = _fitted(area=0.1)
    adv = attack(make_tiny(num_classes=2), images, labels)
    assert attack.skipped == 1
    assert torch.equal(adv[1], images[1])
    assert not torch.equal(adv[0], images[0]) and not torch.equal(adv[2], images[2])
    anywhere = _fitted(area=0.1, no_free_space="anywhere")
    adv = anywhere(make_tiny(num_classes=2), images, labels)
    assert anywhere.skipped == 0 and not torch.equal(adv[1], images[1])
    assert attack.fit_skipped == 0
    before = labels.clone()
    attack.fit(make_tiny(num_classes=2), [(images, labels)], steps=3)
    assert attack.fit_skipped == 3  # image 1, at each of the three steps
    assert torch.equal(labels, before)


def test_perspective_trapezoid_smaller_further_up() -> None:
    ranges = _eot.EOTRanges(rotation=0.0, scale=(1.0, 1.0))
    region = torch.zeros(2, 64, 64, dtype=torch.bool)
    region[0, 60, 32] = True  # near the bottom
    region[1, 36, 32] = True  # further up
    draws = _eot.sample(region, ranges, RandomSource(0, None, "cpu"), torch.float64)
    quad = _eot.corners(draws, 10, (64, 64), ranges)
    top = quad[:, 1, 0] - quad[:, 0, 0]
    bottom = quad[:, 2, 0] - quad[:, 3, 0]
    assert bool((top < bottom).all())  # the far edge is narrower: a trapezoid
    assert float(bottom[1]) < float(bottom[0])  # further up, smaller
    assert torch.allclose(
        draws.centre, torch.tensor([[32.0, 60.0], [32.0, 36.0]], dtype=torch.float64)
    )


def test_eot_draws_differ_per_step_and_image() -> None:
    images, labels = _scenes(batch=2)
    attack = _fitted(area=0.1)
    images[1] = images[0]
    labels[1] = labels[0]
    first = attack.place(images, labels)
    assert not torch.equal(first[0], first[1])  # two draws in one batch
    assert torch.equal(attack.place(images, labels), first)  # the same seed, the same scenes
    assert not torch.equal(attack.place(images, labels, seed=1), first)


# ---------------------------------------------------------------------------- output
def test_saved_png_reloads_to_the_patch(tmp_path: Path) -> None:
    attack = _fitted(area=0.1)
    path = attack.save_patch(tmp_path / "patch.png")
    loaded = torch.from_numpy(np.array(Image.open(path).convert("RGB"))).permute(2, 0, 1)
    assert loaded.shape == attack.perturbation.shape
    assert float((loaded / 255.0 - attack.perturbation).abs().max()) <= 1 / 255


def test_printable_keeps_colours_in_range() -> None:
    low, high = PRINTABLE_RANGE
    attack = _fitted(area=0.1, printable=True, lr=0.5, steps=4, nps=0.1, tv=0.1)
    patch = attack.perturbation
    assert float(patch.min()) >= low and float(patch.max()) <= high
    free = _fitted(area=0.1, lr=0.5, steps=4)
    assert float(free.perturbation.min()) < low or float(free.perturbation.max()) > high


def test_deterministic_under_the_seed() -> None:
    images, labels = _scenes(batch=4, seed=3)
    first, second = _fitted(seed=4), _fitted(seed=4)
    assert first.fit_digest() == second.fit_digest()
    assert first.fit_digest() != _fitted(seed=5).fit_digest()
    model = make_tiny(num_classes=2)
    ids = [10, 11, 12, 13]
    adv = first(model, images, labels, sample_ids=ids)
    assert torch.equal(adv, second(model, images, labels, sample_ids=ids))
    alone = first(model, images[2:3], labels[2:3], sample_ids=ids[2:3])
    assert torch.equal(alone, adv[2:3])  # independent of batch-mates


def test_save_load_and_describe(tmp_path: Path) -> None:
    attack = _fitted(area=0.1, target="free-to-obstacle")
    described = attack.describe()
    assert described["area"] == 0.1 and "eps" not in described and attack.eps == 1.0
    assert described["target"] == "free-to-obstacle"
    attack.save(tmp_path / "patch.safetensors")
    from robustseg.attacks.fitted_files import load_fitted

    loaded = load_fitted(tmp_path / "patch.safetensors")
    assert loaded.fit_digest() == attack.fit_digest()
    images, labels = _scenes()
    model = make_tiny(num_classes=2)
    assert torch.equal(loaded(model, images, labels), attack(model, images, labels))


# ---------------------------------------------------------------------------- strength
IMAGE_SIZE = 48


@functools.cache
def _trained() -> tuple[Any, Any, Any]:
    train_set = DATASETS.create(
        "synthetic-indoor", split="train", image_size=IMAGE_SIZE, num_items=48
    )
    test_set = DATASETS.create(
        "synthetic-indoor", split="test", image_size=IMAGE_SIZE, num_items=16
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = MODELS.create("segformer", num_classes=2, variant="tiny")
    config = engine.TrainConfig(
        epochs=8, batch_size=8, lr=0.05, patience=None, progress=False, device="cpu"
    )
    engine.train(model, DEFENSES.create("none"), train_set, config=config)
    return model.eval(), train_set, test_set


def _scores(model: Any, test_set: Any, attack: Any) -> tuple[float, float]:
    result = engine.evaluate(model, test_set, attack=attack, batch_size=8, device="cpu")
    return float(result.miou), float(result.obstacle_as_free)


@pytest.mark.slow
@pytest.mark.parametrize("goal", [None, "obstacle-to-free"])
def test_fitted_patch_beats_a_random_patch_on_held_out_scenes(goal: str | None) -> None:
    model, train_set, test_set = _trained()
    options = {"area": 0.1, "target": goal, "reach": None, "perspective": False, "seed": 0}
    attack = ATTACKS.create("patch", steps=100, lr=0.05, **options)
    attack.fit(model, torch.utils.data.DataLoader(train_set, batch_size=8))
    random_patch = ATTACKS.create("patch", **options)
    random_patch.state = {"perturbation": torch.rand(attack.perturbation.shape)}
    fitted_miou, fitted_rate = _scores(model, test_set, attack)
    random_miou, random_rate = _scores(model, test_set, random_patch)
    clean_miou, _ = _scores(model, test_set, None)
    assert clean_miou > 0.7, clean_miou
    if goal is None:
        assert fitted_miou < random_miou - 0.01, (fitted_miou, random_miou)
    else:
        assert fitted_rate > random_rate + 0.003, (fitted_rate, random_rate)


@pytest.mark.parametrize("training", [False, True], ids=["eval", "train"])
def test_model_untouched_and_dtypes(training: bool) -> None:
    model = make_tiny(num_classes=2).train(training)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    attack = ATTACKS.create("patch", area=0.05, steps=2).fit(model, [_scenes(seed=5)])
    assert model.training is training
    assert all(p.grad is None and p.requires_grad for p in model.parameters())
    images, labels = _scenes()
    adv = attack(model, images.double(), labels)
    assert adv.dtype == torch.float64 and float(adv.min()) >= 0 and float(adv.max()) <= 1
    with pytest.raises(ConfigError, match="float16"):
        attack(model, images.half(), labels)
    if not training:  # eval mode: BatchNorm statistics untouched by the fit
        assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_goal_targets_follow_the_patch() -> None:
    labels = torch.zeros(1, SIZE, SIZE, dtype=torch.long)
    labels[:, 16:] = FREE
    labels[:, 24:27] = 0  # an obstacle just below the patch
    coverage = torch.zeros(1, 1, SIZE, SIZE)
    coverage[:, :, 20:24, 8:12] = 1.0
    quad = torch.tensor([[[8.0, 20.0], [11.0, 20.0], [11.0, 23.0], [8.0, 23.0]]])
    to_free = ATTACKS.create("patch", target="obstacle-to-free", reach=1.0)
    goal = to_free._goal_labels(labels, coverage, quad)
    hit = goal != 255
    assert bool((goal[hit] == FREE).all()) and bool((labels[hit] == 0).all())
    assert bool(hit[:, 24:27, 5:15].all())  # the obstacle near the patch ...
    assert not bool(hit[:, :16].any()) and not bool(hit[:, :, 15:].any())  # ... only
    phantom = ATTACKS.create("patch", target="free-to-obstacle", reach=None)
    goal = phantom._goal_labels(labels, coverage, quad)
    assert bool((goal[labels == FREE] == 0).all()) and bool((goal[labels == 0] == 255).all())


@pytest.mark.parametrize(("height", "width", "area"), [(24, 80, 0.1), (32, 32, 0.5)])
def test_placement_is_finite_near_the_horizon(height: int, width: int, area: float) -> None:
    """Centres near the horizon and large patches: no NaN (the homography diverges there)."""
    attack = ATTACKS.create("patch", area=area, scale=(0.8, 1.3), rotation=45.0)
    images = torch.rand(4, 3, height, width, generator=torch.Generator().manual_seed(0))
    labels = torch.ones(4, height, width, dtype=torch.long)  # free everywhere
    patch = torch.rand(3, 8, 8)
    for seed in range(40):
        scenes, coverage, _, _ = attack._scene(
            images, labels, patch, RandomSource(seed, None, "cpu")
        )
        assert bool(torch.isfinite(scenes).all()) and bool(torch.isfinite(coverage).all()), seed
