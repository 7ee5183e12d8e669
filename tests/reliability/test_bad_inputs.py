"""Bad input everywhere: every problem is a robustseg error naming the culprit, or a
documented handling; never a hang or a traceback from inside a dependency.

- Datasets: the same matrix of bad files for every file-reading ``DATASETS`` entry
  (corrupt, truncated, empty, decompression-bomb images; odd image modes; masks of the wrong
  size, mode or values; unpaired names; symlink loops; non-UTF-8 names).
- Bench config and CLI: wrong types, unknown keys, out-of-range values (eps, steps, lambda,
  image size), checked before any work starts.
- Models: inputs outside [0, 1], wrong channel count, NaN/inf, integer dtype, wrong rank.
"""

from __future__ import annotations

import io
import os
import struct
import subprocess
import sys
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from PIL import Image

from robustseg import DATASETS, MODELS
from robustseg.bench import BenchConfig
from robustseg.bench.config import from_mapping
from robustseg.bench.runner import run_bench
from robustseg.datasets._files import FilePairsDataset
from robustseg.errors import ConfigError, DataError, RobustSegError

H, W = 12, 16
pytestmark = pytest.mark.timeout(120)  # a hang is a failure, not a stuck CI job


@dataclass
class Layout:
    """Where a dataset wants its files, its valid mask values and how to build it."""

    images: Path
    masks: Path
    good_values: tuple[int, int]
    bad_value: int
    make: Callable[..., Any]


def _folder(root: Path) -> Layout:
    return Layout(
        root / "images",
        root / "masks",
        (0, 1),
        7,
        lambda **kw: DATASETS.create("folder", root=root, class_names=["a", "b"], **kw),
    )


def _freespace(root: Path) -> Layout:
    base = root / "lab" / "positive"
    return Layout(
        base / "images",
        base / "labels",
        (0, 255),
        128,
        lambda **kw: DATASETS.create("freespace-folder", split="train", root=root, **kw),
    )


def _camvid(root: Path) -> Layout:
    return Layout(
        root / "train" / "images",
        root / "train" / "labels",
        (3, 11),
        12,
        lambda **kw: DATASETS.create("camvid", split="train", root=root, **kw),
    )


LAYOUTS: dict[str, Callable[[Path], Layout]] = {
    "folder": _folder,
    "freespace-folder": _freespace,
    "camvid": _camvid,
}


def test_every_file_reading_dataset_is_in_the_matrix() -> None:
    file_based = {
        name for name in DATASETS.list() if issubclass_safe(DATASETS.get(name), FilePairsDataset)
    }
    assert file_based == set(LAYOUTS), "add a Layout for new file-reading datasets"


def issubclass_safe(obj: Any, cls: type) -> bool:
    return isinstance(obj, type) and issubclass(obj, cls)


def _png(array: np.ndarray, mode: str | None = None) -> bytes:
    buffer = io.BytesIO()
    (Image.fromarray(array, mode=mode) if mode else Image.fromarray(array)).save(buffer, "PNG")
    return buffer.getvalue()


def _jpeg(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, "JPEG", quality=90)
    return buffer.getvalue()


def _bomb_png(width: int, height: int) -> bytes:
    """A valid PNG header claiming a huge size (PIL's decompression-bomb guard)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + data))
        return struct.pack(">I", len(data)) + kind + data + crc

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b""))
        + chunk(b"IEND", b"")
    )


NOISE = np.random.default_rng(0).integers(0, 255, (32, 32, 3), dtype=np.uint8)
BAD_IMAGES = {
    "corrupt.png": b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 2,
    "garbage.png": os.urandom(300),
    "truncated.png": _png(NOISE)[: len(_png(NOISE)) // 2],
    "truncated.jpg": _jpeg(NOISE)[: len(_jpeg(NOISE)) // 2],
    "empty.png": b"",
    "text.png": b"this is not an image\n",
    "bomb.png": _bomb_png(60_000, 60_000),
}


@pytest.fixture(params=sorted(LAYOUTS))
def layout(request: pytest.FixtureRequest, tmp_path: Path) -> Layout:
    """A dataset root with two good pairs (``ok0``, ``ok1``)."""
    built = LAYOUTS[request.param](tmp_path / "root")
    for i in range(2):
        write(built.images / f"ok{i}.png", _png(np.full((H, W, 3), 60 * (i + 1), np.uint8)))
        write(built.masks / f"ok{i}.png", _png(_mask(built)))
    return built


def write(path: Path, data: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def _mask(layout: Layout, height: int = H, width: int = W) -> np.ndarray:
    mask = np.full((height, width), layout.good_values[0], np.uint8)
    mask[:, width // 2 :] = layout.good_values[1]
    return mask


def _index(data: Any, stem: str) -> int:
    """The index of the pair with ``stem`` (freespace-folder prefixes the scene: lab/x)."""
    stems = [s.rsplit("/", 1)[-1] for s, _, _ in data.pairs]
    return stems.index(stem)


@pytest.mark.parametrize("name", sorted(BAD_IMAGES))
def test_bad_image_files(layout: Layout, name: str) -> None:
    write(layout.images / name, BAD_IMAGES[name])
    write(layout.masks / f"{Path(name).stem}.png", _png(_mask(layout)))
    data = layout.make()
    data[_index(data, "ok0")]  # the good neighbours still load
    with pytest.raises(DataError, match="Cannot read image file") as err:
        data[_index(data, Path(name).stem)]
    assert name in str(err.value)


@pytest.mark.parametrize("name", ["corrupt.png", "truncated.png", "empty.png", "text.png"])
def test_bad_mask_files(layout: Layout, name: str) -> None:
    write(layout.images / name, _png(NOISE))
    write(layout.masks / name, BAD_IMAGES[name])
    data = layout.make()
    with pytest.raises(DataError, match=rf"Cannot read mask file '.*{name}'"):
        data[_index(data, Path(name).stem)]


def _save_mode(path: Path, rgb: np.ndarray, mode: str) -> np.ndarray:
    """Save ``rgb`` converted to ``mode``; return the RGB [0, 1] image the docs promise."""
    path.parent.mkdir(parents=True, exist_ok=True)
    img = Image.fromarray(rgb)
    if mode == "RGBA":
        Image.fromarray(np.dstack([rgb, np.zeros(rgb.shape[:2], np.uint8)])).save(path)
        return rgb / 255.0  # alpha dropped, colour kept even where fully transparent
    if mode == "I;16":
        deep = (rgb[..., 0].astype(np.uint16) * 257).astype(np.uint16)
        Image.fromarray(deep).save(path)
        return np.repeat((deep / 65535.0)[..., None], 3, axis=2)
    if mode == "CMYK":
        img.convert("CMYK").save(path.with_suffix(".jpg"), quality=95)
        return rgb / 255.0
    converted = img.convert(mode)
    if mode == "P":
        converted.info["transparency"] = 0
        converted.save(path, transparency=0)
    else:
        converted.save(path)
    return np.asarray(converted.convert("RGB")) / 255.0


@pytest.mark.parametrize("mode", ["RGBA", "LA", "L", "1", "P", "I;16", "CMYK"])
def test_image_modes_are_converted_to_rgb(layout: Layout, mode: str) -> None:
    rgb = np.random.default_rng(1).integers(0, 256, (H, W, 3), dtype=np.uint8)
    expected = _save_mode(layout.images / "odd.png", rgb, mode)
    write(layout.masks / "odd.png", _png(_mask(layout)))
    data = layout.make()
    image, _ = data[_index(data, "odd")]
    assert image.shape == (3, H, W) and image.dtype == torch.float32
    assert bool(torch.isfinite(image).all()) and 0 <= float(image.min()) <= float(image.max()) <= 1
    got = image.permute(1, 2, 0).numpy()
    tolerance = 0.08 if mode == "CMYK" else 1e-5  # JPEG is lossy
    assert np.abs(got - expected).mean() <= tolerance, mode


def test_mask_of_the_wrong_size_names_both_files(layout: Layout) -> None:
    write(layout.images / "big.png", _png(np.zeros((20, 30, 3), np.uint8)))
    write(layout.masks / "big.png", _png(_mask(layout, 20, 31)))
    data = layout.make()
    with pytest.raises(DataError, match=r"big\.png' is 31x20.*big\.png' is 30x20"):
        data[_index(data, "big")]


def test_unknown_mask_values_name_file_and_value(layout: Layout) -> None:
    mask = _mask(layout)
    mask[0, 0] = layout.bad_value
    write(layout.images / "odd.png", _png(NOISE[:H, :W]))
    write(layout.masks / "odd.png", _png(mask))
    data = layout.make()
    with pytest.raises(DataError, match=rf"odd\.png.*{layout.bad_value}"):
        data[_index(data, "odd")]


def test_colour_mask_is_refused(layout: Layout) -> None:
    mask = np.repeat(_mask(layout)[..., None], 3, axis=2)
    mask[0, 0] = (1, 2, 3)
    write(layout.images / "odd.png", _png(NOISE[:H, :W]))
    write(layout.masks / "odd.png", _png(mask))
    data = layout.make()
    with pytest.raises(DataError, match=r"odd\.png.*colour"):
        data[_index(data, "odd")]


def test_names_that_do_not_pair(layout: Layout) -> None:
    write(layout.images / "lonely.png", _png(NOISE))
    write(layout.masks / "ghost.png", _png(_mask(layout)))
    with pytest.raises(DataError) as err:
        layout.make()
    assert "lonely" in str(err.value) and "ghost" in str(err.value)
    assert len(layout.make(strict=False)) == 2


def test_symlink_loops_do_not_hang(layout: Layout) -> None:
    os.symlink("loop.png", layout.images / "loop.png")
    os.symlink(".", layout.images / "again")
    with pytest.raises(DataError, match=r"Cannot access '.*loop\.png'"):
        layout.make()
    assert len(layout.make(strict=False)) == 2


def test_non_utf8_names(layout: Layout) -> None:
    name = b"caf\xe9.png"
    try:
        for folder, data in ((layout.images, _png(NOISE[:H, :W])), (layout.masks, b"broken")):
            with open(os.path.join(os.fsencode(folder), name), "wb") as handle:
                handle.write(data)
    except OSError:
        pytest.skip("the file system does not accept non-UTF-8 names")
    data = layout.make()
    stem = next(s.rsplit("/", 1)[-1] for s, _, _ in data.pairs if "caf" in s)
    with pytest.raises(DataError) as err:
        data[_index(data, stem)]
    message = str(err.value)
    assert "caf\\xe9.png" in message
    message.encode("utf-8")  # printable: no lone surrogates


def test_every_bad_file_is_reported_in_one_error(layout: Layout) -> None:
    write(layout.images / "broken.png", BAD_IMAGES["corrupt.png"])
    write(layout.masks / "broken.png", _png(_mask(layout)))
    write(layout.images / "big.png", _png(np.zeros((20, 30, 3), np.uint8)))
    write(layout.masks / "big.png", _png(_mask(layout, 20, 31)))
    odd = _mask(layout)
    odd[0, 0] = layout.bad_value
    write(layout.images / "odd.png", _png(NOISE[:H, :W]))
    write(layout.masks / "odd.png", _png(odd))
    data = layout.make()
    data[_index(data, "ok1")]  # good items still load
    with pytest.raises(DataError) as err:
        data[_index(data, "odd")]
    first, *rest = str(err.value).splitlines()
    assert "odd.png" in first and str(layout.bad_value) in first  # the item asked for first
    assert "2 more of the 5 pairs" in rest[0]
    assert any("Cannot read image file" in line and "broken.png" in line for line in rest)
    assert any("big.png' is 31x20" in line for line in rest)
    with pytest.raises(DataError) as checked:
        data.check_files()
    listed = str(checked.value)
    assert listed.startswith("3 of the 5 pairs")
    assert all(name in listed for name in ("broken.png", "big.png", "odd.png"))


def test_many_bad_files_are_listed_up_to_a_limit(layout: Layout) -> None:
    for i in range(24):
        write(layout.images / f"bad{i:02d}.png", b"")
        write(layout.masks / f"bad{i:02d}.png", _png(_mask(layout)))
    data = layout.make()
    with pytest.raises(DataError) as err:
        data[_index(data, "bad00")]
    lines = str(err.value).splitlines()
    assert "23 more of the 26 pairs" in lines[1]
    assert len([line for line in lines if line.startswith("  - ")]) == 20
    assert lines[-1] == "  ... and 3 more"
    with pytest.raises(DataError, match=r"(?m)^  \.\.\. and 19 more$"):
        data.check_files(limit=5)
    with pytest.raises(ConfigError, match="limit"):
        data.check_files(limit=0)
    layout.make(strict=False)  # pairing is fine: only contents are bad


def test_every_file_sharing_a_stem_is_reported(layout: Layout) -> None:
    for stem in ("twin", "other"):
        write(layout.images / f"{stem}.png", _png(NOISE))
        write(layout.images / f"{stem}.jpg", _jpeg(NOISE))
    with pytest.raises(DataError) as err:
        layout.make()
    message = str(err.value)
    assert "'twin'" in message and "'other'" in message and "share the stem" in message


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_missing_root_names_it(name: str, tmp_path: Path) -> None:
    with pytest.raises(DataError, match="nowhere"):
        LAYOUTS[name](tmp_path / "nowhere").make()


# --------------------------------------------------------------------------- config and CLI
BAD_CONFIGS = {
    "eps-negative": ({"eps": [0, -0.1]}, "eps"),
    "eps-above-one": ({"eps": [2]}, "eps"),
    "eps-string": ({"eps": "lots"}, "eps"),
    "eps-nan": ({"eps": [float("nan")]}, "eps"),
    "epochs-string": ({"epochs": "3"}, "epochs"),
    "epochs-zero": ({"epochs": 0}, "epochs"),
    "image-size-tiny": ({"image_size": 2}, "image_size"),
    "image-size-float": ({"image_size": 32.5}, "image_size"),
    "unknown-key": ({"epoch": 3}, "epoch"),
    "models-not-list": ({"models": 3}, "models"),
    "model-without-name": ({"models": [{"args": {}}]}, "name"),
    "args-not-table": ({"defenses": [{"name": "at", "args": 3}]}, "args"),
    "seed-string": ({"seed": "zero"}, "seed"),
    "device-list": ({"device": ["cpu"]}, "device"),
}


@pytest.mark.parametrize("case", sorted(BAD_CONFIGS))
def test_bad_bench_config_values(case: str) -> None:
    mapping, culprit = BAD_CONFIGS[case]
    with pytest.raises(ConfigError, match=culprit):
        from_mapping(mapping)


BAD_ARGS = {
    "pgd-steps-zero": ({"attacks": [{"name": "pgd", "args": {"steps": 0}}]}, "steps"),
    "pgd-steps-float": ({"attacks": [{"name": "pgd", "args": {"steps": 2.5}}]}, "steps"),
    "pgd-unknown-arg": ({"attacks": [{"name": "pgd", "args": {"stpes": 2}}]}, "stpes"),
    "hidden-lambda-negative": ({"defenses": [{"name": "hidden-at", "args": {"lam": -1}}]}, "lam"),
    "at-eps-too-big": (
        {"defenses": [{"name": "at", "args": {"attack": {"name": "pgd", "eps": 3}}}]},
        "eps",
    ),
    "model-unknown-arg": (
        {"models": [{"name": "segformer", "args": {"varaint": "b0"}}]},
        "varaint",
    ),
    "unknown-attack": ({"attacks": ["pdg"]}, "pgd"),
}


@pytest.mark.parametrize("case", sorted(BAD_ARGS))
def test_bad_component_arguments_fail_before_any_work(case: str, tmp_path: Path) -> None:
    mapping, culprit = BAD_ARGS[case]
    config = from_mapping({"out": str(tmp_path / "out"), **mapping}, base=BenchConfig())
    with pytest.raises(ConfigError, match=culprit):
        run_bench(config, progress=False)
    assert not (tmp_path / "out").exists()  # nothing trained, nothing written


CLI_CASES = {
    "eval-eps": (["eval", "--checkpoint", "x.safetensors", "--eps", "0,-1"], "--eps"),
    "eval-eps-text": (["eval", "--checkpoint", "x.safetensors", "--eps", "a"], "--eps"),
    "train-image-size": (["train", "--out", "{tmp}/t", "--image-size", "0x4"], "--image-size"),
    "train-model-arg": (["train", "--out", "{tmp}/t", "--model-arg", "=3"], "--model-arg"),
    "train-epochs": (["train", "--out", "{tmp}/t", "--epochs", "0"], "epochs"),
    "train-lr": (["train", "--out", "{tmp}/t", "--lr", "-0.1"], "lr"),
    "train-unknown-defense": (["train", "--out", "{tmp}/t", "--defense", "hiden-at"], "hidden-at"),
    "bench-eps": (["bench", "--out", "{tmp}/b", "--eps", "0,5"], "eps"),
    "bench-missing-config": (["bench", "{tmp}/absent.toml"], "absent.toml"),
    "bench-bad-toml": (["bench", "{tmp}/bad.toml"], "bad.toml"),
    "bench-unknown-key": (["bench", "{tmp}/typo.toml"], "epoch"),
}


@pytest.mark.parametrize("case", sorted(CLI_CASES))
@pytest.mark.slow  # separate processes: seconds each (daily runs stay short)
def test_cli_errors_are_one_clear_line(case: str, tmp_path: Path) -> None:
    (tmp_path / "bad.toml").write_text("eps = [0, 0.01\n")
    (tmp_path / "typo.toml").write_text("epoch = 3\n")
    args, culprit = CLI_CASES[case]
    proc = subprocess.run(
        [sys.executable, "-m", "robustseg", *(a.format(tmp=tmp_path) for a in args)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "ROBUSTSEG_NO_PLUGINS": "1"},
    )
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.startswith("Error: "), proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    assert culprit in proc.stderr, proc.stderr


# --------------------------------------------------------------------------- strict booleans
def _grey_label_layout(root: Path) -> Path:
    """freespace-folder data whose labels hold a JPEG-like grey fringe (value 128)."""
    label = _mask(_freespace(root))
    label[0, :4] = 128
    for split_dir in ("positive", "challenging"):
        for i in range(2):
            base = root / "lab" / split_dir
            write(base / "images" / f"x{i}.png", _png(np.full((H, W, 3), 90, np.uint8)))
            write(base / "labels" / f"x{i}.png", _png(label))
    return root


def _robustseg(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "robustseg", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "ROBUSTSEG_NO_PLUGINS": "1"},
    )


def _one_clear_error(proc: subprocess.CompletedProcess[str], *culprits: str) -> None:
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("Error: ")]
    assert len(errors) == 1, proc.stderr
    for culprit in culprits:  # in the error (which may list several files) or its hint
        assert culprit in proc.stderr.split("Hint: ")[0], proc.stderr


TRAIN = ["train", "--dataset", "freespace-folder", "--model-arg", "variant=tiny"]
TRAIN_RUN = ["--image-size", "16", "--epochs", "1", "--batch-size", "2", "--no-progress"]


@pytest.mark.parametrize(
    ("value", "culprits"), [("no", ("labels/x", "128")), ("nope", ("threshold", "'nope'"))]
)
@pytest.mark.slow  # separate processes: seconds each (daily runs stay short)
def test_cli_dataset_arg_booleans_are_strict(
    tmp_path: Path, value: str, culprits: tuple[str, ...]
) -> None:
    # "no" used to act as True: the grey labels were binarised and the run went ahead.
    root = _grey_label_layout(tmp_path / "data")
    proc = _robustseg(
        *TRAIN,
        "--data-root",
        root,
        "--dataset-arg",
        f"threshold={value}",
        "--out",
        tmp_path / "t",
        *TRAIN_RUN,
    )
    _one_clear_error(proc, *culprits)


@pytest.mark.parametrize(
    ("line", "culprits"),
    [
        ('threshold = "false"', ("labels/x", "128")),
        ('threshold = "nope"', ("threshold", "'nope'")),
        ('strict = "nope"', ("strict", "'nope'")),
    ],
)
@pytest.mark.slow  # separate processes: seconds each (daily runs stay short)
def test_toml_dataset_booleans_are_strict(
    tmp_path: Path, line: str, culprits: tuple[str, ...]
) -> None:
    root = _grey_label_layout(tmp_path / "data")
    config = tmp_path / "bench.toml"
    config.write_text(
        f'out = "{tmp_path / "out"}"\ndataset = "freespace-folder"\nimage_size = 16\n'
        "epochs = 1\neps = [0, 0.01]\n"
        'models = [{ name = "segformer", args = { variant = "tiny" } }]\n'
        f'defenses = ["none"]\nattacks = ["fgsm"]\n\n[dataset_args]\nroot = "{root}"\n{line}\n'
    )
    _one_clear_error(_robustseg("bench", config), *culprits)


@pytest.mark.parametrize(
    ("value", "expected"), [("false", False), ("no", False), ("1", True), ("on", True)]
)
def test_dataset_booleans_parsed_at_creation(tmp_path: Path, value: str, expected: bool) -> None:
    root = _grey_label_layout(tmp_path / "data")
    data = DATASETS.create("freespace-folder", root=root, threshold=value, strict=value)
    assert data.threshold is expected and data.strict is expected
    if expected:
        assert int(data[0][1].max()) == 1  # binarised, as asked
    else:
        with pytest.raises(DataError, match=r"x0\.png.*128"):
            data[0]


# --------------------------------------------------------------------------- models
BAD_INPUTS: dict[str, tuple[Callable[[], Any], str]] = {
    "above-one": (lambda: torch.full((1, 3, 32, 32), 2.0), r"\[0, 1\]"),
    "negative": (lambda: torch.full((1, 3, 32, 32), -0.5), r"\[0, 1\]"),
    "normalised": (lambda: torch.randn(1, 3, 32, 32), r"\[0, 1\]"),
    "nan": (lambda: torch.full((1, 3, 32, 32), float("nan")), "NaN"),
    "inf": (lambda: torch.full((1, 3, 32, 32), float("inf")), r"\[0, 1\]|inf"),
    "one-channel": (lambda: torch.rand(1, 1, 32, 32), r"\[B, 3, H, W\]"),
    "four-channels": (lambda: torch.rand(1, 4, 32, 32), r"\[B, 3, H, W\]"),
    "no-batch": (lambda: torch.rand(3, 32, 32), r"\[B, 3, H, W\]"),
    "uint8": (lambda: torch.zeros(1, 3, 32, 32, dtype=torch.uint8), "floating point"),
    "not-a-tensor": (lambda: np.zeros((1, 3, 32, 32), np.float32), "torch.Tensor"),
}


def _tiny_models() -> list[str]:
    return [name for name in MODELS.list() if hasattr(MODELS.get(name), "tiny_kwargs")]


@pytest.fixture(scope="module", params=_tiny_models())
def tiny_model(request: pytest.FixtureRequest) -> Any:
    entry = MODELS.get(request.param)
    return MODELS.create(request.param, num_classes=2, **dict(entry.tiny_kwargs)).eval()


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_model_inputs_are_checked(tiny_model: Any, case: str) -> None:
    make, pattern = BAD_INPUTS[case]
    with pytest.raises(ConfigError, match=pattern) as err:
        tiny_model(make())
    assert "images" in str(err.value)
    assert isinstance(err.value, RobustSegError)
