"""Bench configuration: TOML, flags, sweeps and bad input."""

from __future__ import annotations

from pathlib import Path

import pytest

from robustseg.bench.config import (
    BenchConfig,
    ComponentSpec,
    from_mapping,
    load_config,
    quick_config,
)
from robustseg.errors import ConfigError


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bench.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_defaults_are_the_documented_default_run() -> None:
    config = BenchConfig()
    assert config.dataset == "synthetic-indoor"
    assert [d.name for d in config.defenses] == ["none", "at", "mixed-at", "hidden-at"]
    assert [a.name for a in config.attacks] == ["pgd"]
    assert config.eps == (0.0, 0.005, 0.01, 0.02, 0.05)
    assert config.models[0].name == "segformer"


def test_toml_with_tables_and_sweep(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """
out = "runs/x"
dataset = "camvid"
eps = [0.01, 0, 0.01]
image_size = [48, 64]
models = ["segformer", "deeplabv3"]

[dataset_args]
mode = "binary"

[[defenses]]
name = "none"

[[defenses]]
name = "hidden-at"
args = { layers = ["encoder.stage4"] }
sweep = { lam = [0.1, 1, 10] }

[[attacks]]
name = "pgd"
args = { steps = 5 }
""",
    )
    config = load_config(path)
    assert config.out == Path("runs/x")
    assert config.eps == (0.0, 0.01)  # sorted, deduplicated
    assert config.image_size == (48, 64)
    assert [m.name for m in config.models] == ["segformer", "deeplabv3"]
    labels = [d.display for d in config.defenses]
    assert labels == ["none", "hidden-at(lam=0.1)", "hidden-at(lam=1)", "hidden-at(lam=10)"]
    assert config.defenses[1].args == {"layers": ["encoder.stage4"], "lam": 0.1}
    assert config.attacks[0].args == {"steps": 5}
    again = from_mapping(config.to_dict())
    assert again == config


def test_flags_override_file(tmp_path: Path) -> None:
    path = write(tmp_path, 'dataset = "camvid"\nepochs = 3\n')
    config = load_config(path, {"epochs": 1, "defenses": "none,at", "eps": "0,0.02"})
    assert config.dataset == "camvid" and config.epochs == 1
    assert [d.name for d in config.defenses] == ["none", "at"]
    assert config.eps == (0.0, 0.02)


def test_quick_preset_is_small() -> None:
    quick = quick_config()
    assert quick.max_train_items <= 64 and quick.epochs <= 2 and quick.image_size <= 48


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("epoch = 3\n", "Unknown bench config key `epoch`. Did you mean `epochs`?"),
        ("eps = [-0.1]\n", "in [0, 1]"),
        ("eps = 'a,b'\n", "comma-separated list of numbers"),
        ("epochs = 0\n", "Expected argument `epochs` to be an int >= 1, but got 0"),
        ("image_size = 4\n", "image_size"),
        ("defenses = []\n", "non-empty list"),
        ("defenses = ['at', 'at']\n", "Duplicate entry 'at'"),
        ("[[defenses]]\nname = 'at'\nargz = {}\n", "Unknown key `argz`"),
        ("[[defenses]]\nname = 'hidden-at'\nsweep = { lam = 1 }\n", "non-empty list"),
        ("dataset = 3\n", "`dataset` to be a string"),
        ("eps = [0.1\n", "not valid TOML"),
    ],
)
def test_bad_config_names_the_culprit(tmp_path: Path, text: str, message: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert message in str(info.value)
    assert str(path) in str(info.value)


def test_missing_config_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")


def test_component_spec_display() -> None:
    assert ComponentSpec("pgd").display == "pgd"
    assert ComponentSpec("pgd", {}, "strong").display == "strong"
