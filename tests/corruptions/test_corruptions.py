"""The corruption contract, the imagecorruptions reference and bad input (robustseg.corruptions)."""

from __future__ import annotations

import itertools
import sys

import numpy as np
import pytest
import torch

from robustseg import DATASETS
from robustseg.corruptions import CORRUPTIONS
from robustseg.corruptions.common import COMMON, reference_corrupt
from robustseg.errors import ConfigError, MissingDependencyError, UnknownNameError

ROBOT = (
    "robot:motion-blur",
    "robot:low-light",
    "robot:glare",
    "robot:rain",
    "robot:snow",
    "robot:jpeg",
)
ALL = list(COMMON) + list(ROBOT)


def scenes(n: int = 3, size: int = 48) -> torch.Tensor:
    """Real (smooth, structured) images: synthetic-indoor scenes."""
    data = DATASETS.create("synthetic-indoor", split="test", image_size=size, num_items=n, seed=2)
    return torch.stack([data[i][0] for i in range(n)]).float()


@pytest.fixture(scope="module")
def images() -> torch.Tensor:
    return scenes()


def test_registry_lists_every_entry() -> None:
    assert set(ALL) <= set(CORRUPTIONS.list())
    assert set(CORRUPTIONS.list("robot:*")) == set(ROBOT)
    assert {CORRUPTIONS.create(n).family for n in COMMON} == {"common"}
    assert {CORRUPTIONS.create(n).family for n in ROBOT} == {"robot"}


@pytest.mark.parametrize("name", ALL)
def test_contract_shape_dtype_range_determinism(name: str, images: torch.Tensor) -> None:
    corrupt = CORRUPTIONS.create(name)
    x = images[:2] if name == "glass_blur" else images
    for dtype in (torch.float32, torch.float64):
        xs = x.to(dtype)
        out = corrupt(xs, 3, seed=5, sample_ids=list(range(len(xs))))
        assert out.shape == xs.shape and out.dtype == dtype and out.device == xs.device
        assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0
        assert not out.equal(xs), f"{name} left the images unchanged"
    again = corrupt(x, 3, seed=5, sample_ids=list(range(len(x))))
    assert torch.equal(corrupt(x, 3, seed=5, sample_ids=list(range(len(x)))), again)
    # Per image: the same with its batch-mates gone or the batch reordered.
    alone = corrupt(x[1:2], 3, seed=5, sample_ids=[1])
    assert torch.equal(alone, again[1:2])
    assert torch.equal(
        corrupt(x.flip(0), 3, seed=5, sample_ids=list(range(len(x)))[::-1]), again.flip(0)
    )
    # Deterministic from the seed: another seed changes random ones (the deterministic
    # ones - contrast, brightness, defocus/zoom blur, pixelate, jpeg, snow cover - do not).
    if name in (
        "gaussian_noise",
        "shot_noise",
        "impulse_noise",
        "robot:rain",
        "robot:glare",
        "fog",
    ):
        assert not torch.equal(corrupt(x, 3, seed=6, sample_ids=list(range(len(x)))), again)


def test_global_random_state_is_left_alone(images: torch.Tensor) -> None:
    np.random.seed(1)
    torch.manual_seed(1)
    expected_np, expected_torch = np.random.rand(), torch.rand(1)
    np.random.seed(1)
    torch.manual_seed(1)
    for name in ("gaussian_noise", "robot:rain", "robot:snow", "robot:low-light"):
        CORRUPTIONS.create(name)(images, 2, seed=0)
    assert np.random.rand() == expected_np and torch.equal(torch.rand(1), expected_torch)


@pytest.mark.parametrize(
    "name",
    ["gaussian_noise", "shot_noise", "impulse_noise", "defocus_blur", "motion_blur", "zoom_blur",
     "contrast", "brightness", "fog", "pixelate", "robot:motion-blur", "robot:low-light",
     "robot:glare", "robot:rain", "robot:jpeg"],
)  # fmt: skip
def test_severity_increases_damage(name: str) -> None:
    x = scenes(4, 64)
    corrupt = CORRUPTIONS.create(name)
    damage = [float((corrupt(x, s, seed=0) - x).abs().mean()) for s in range(1, 6)]
    assert damage[-1] > damage[0], damage
    assert all(b >= a - 1e-3 for a, b in itertools.pairwise(damage)), damage


@pytest.mark.parametrize("name", [n for n in COMMON if n != "glass_blur"])
def test_common_equal_the_reference_with_the_same_seed(name: str, images: torch.Tensor) -> None:
    from robustseg.seeding import derive_seed

    out = CORRUPTIONS.create(name)(images, 4, seed=7, sample_ids=[10, 11, 12])
    for i, sid in enumerate([10, 11, 12]):
        image = (images[i] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
        reference = reference_corrupt(np.ascontiguousarray(image), name, 4, derive_seed(7, sid))
        ours = (out[i] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
        np.testing.assert_array_equal(ours, reference)


def test_reference_is_the_package_call_under_numpy_seed(images: torch.Tensor) -> None:
    import imagecorruptions

    image = (images[0] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy().copy()
    np.random.seed(123)
    direct = imagecorruptions.corrupt(image, severity=2, corruption_name="gaussian_noise")
    np.testing.assert_array_equal(reference_corrupt(image, "gaussian_noise", 2, 123), direct)


def test_impulse_noise_follows_the_reference_amount(images: torch.Tensor) -> None:
    # imagecorruptions' s&p amounts per severity: a pixel value is replaced with that rate.
    x = scenes(2, 64)
    for severity, amount in zip(range(1, 6), (0.03, 0.06, 0.09, 0.17, 0.27), strict=True):
        out = CORRUPTIONS.create("impulse_noise")(x, severity, seed=0)
        changed = (out - x).abs() > 2 / 255
        assert abs(float(changed.float().mean()) - amount) < 0.35 * amount + 0.01


def test_robot_jpeg_agrees_with_the_common_jpeg(images: torch.Tensor) -> None:
    ours = CORRUPTIONS.create("robot:jpeg")(images, 1, seed=0)
    pil = CORRUPTIONS.create("jpeg_compression")(images, 1, seed=0)
    assert float((ours - pil).abs().mean()) < 0.03


def test_frost_finds_its_images_without_pkg_resources(images: torch.Tensor) -> None:
    out = CORRUPTIONS.create("frost")(images, 1, seed=0)
    assert out.shape == images.shape
    # The stand-in served the import only: code probing for pkg_resources finds none.
    assert "pkg_resources" not in sys.modules


def test_unknown_name_suggests() -> None:
    with pytest.raises(UnknownNameError, match="Did you mean 'gaussian_noise'"):
        CORRUPTIONS.create("gausian_noise")
    with pytest.raises(UnknownNameError, match="robot:glare"):
        CORRUPTIONS.create("robot:glair")


@pytest.mark.parametrize("severity", [0, 6, -1, 2.0, True, "3"])
def test_severity_outside_1_to_5_is_refused(severity: object, images: torch.Tensor) -> None:
    with pytest.raises(ConfigError, match="`severity`"):
        CORRUPTIONS.create("contrast")(images, severity)  # type: ignore[arg-type]


def test_bad_images_are_refused(images: torch.Tensor) -> None:
    corrupt = CORRUPTIONS.create("gaussian_noise")
    with pytest.raises(ConfigError, match="images"):
        corrupt(images * 2, 1)
    with pytest.raises(ConfigError, match="32 x 32"):
        corrupt(images[:, :, :16, :16], 1)
    with pytest.raises(ConfigError, match="sample_ids"):
        corrupt(images, 1, sample_ids=[1])


def test_missing_packages_give_the_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    from robustseg.corruptions import _imagecorruptions, robot

    monkeypatch.setattr(_imagecorruptions, "_LOADED", [])
    monkeypatch.setitem(sys.modules, "imagecorruptions", None)  # import fails
    with pytest.raises(MissingDependencyError, match="imagecorruptions") as info:
        _imagecorruptions.load()
    assert "robustseg[corruptions]" in (info.value.hint or "")
    monkeypatch.setitem(sys.modules, "kornia.filters", None)
    with pytest.raises(MissingDependencyError, match="kornia") as info:
        CORRUPTIONS.create("robot:motion-blur")(scenes(1, 32), 1)
    assert "robustseg[corruptions]" in (info.value.hint or "")
    assert robot.__name__ == "robustseg.corruptions.robot"


def test_import_robustseg_does_not_import_the_packages() -> None:
    import subprocess

    code = (
        "import sys, robustseg; robustseg.CORRUPTIONS; "
        "print(any(m in sys.modules for m in ('torch', 'imagecorruptions', 'kornia')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
