"""Bench configuration: TOML, flags, sweeps and bad input."""

from __future__ import annotations

import dataclasses
import json
import pickle
from pathlib import Path

import pytest

from robustseg.bench.components import ComponentSpec
from robustseg.bench.config import BenchConfig, from_mapping
from robustseg.bench.config_file import load_config
from robustseg.bench.quick import quick_config, quick_keeps
from robustseg.cli import main
from robustseg.cli._options import parse_image_size
from robustseg.cli.bench import bench_settings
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
        ("eps = 'a,b'\n", "Expected `eps` to be a TOML array of numbers"),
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


# --------------------------------------------------------------------------- strict values
@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[train]\nbatchsize = 4\n", "[train] unknown key `batchsize`. Did you mean `batch_size`?"),
        (
            "[train]\nlr = -1\n",
            "[train] Expected argument `lr` to be a finite float > 0, but got -1",
        ),
        ("[train]\namp = 'nope'\n", "[train] Expected argument `amp` to be a bool"),
        ("[train]\npatience = '3'\n", "[train] Expected argument `patience` to be an int, but"),
        ("train = 3\n", "Expected `train` to be a table, but got 3"),
        ("epochs = '3'\n", "Expected argument `epochs` to be an int, but got '3'"),
        ("epochs = 2.5\n", "Expected argument `epochs` to be an int, but got 2.5"),
        ("eval_batch_size = true\n", "Expected argument `eval_batch_size` to be an int, but"),
        ("seed = -1\n", "Expected argument `seed` to be an int >= 0, but got -1"),
        ("max_test_items = -3\n", "Expected argument `max_test_items` to be an int >= 0"),
        ("image_size = [48]\n", "Expected `image_size` to be an int or [H, W], but got [48]"),
        ("image_size = [48, 8]\n", "`image_size` to be an int in [16, 4096], but got 8"),
        ("eps = [nan]\n", "Expected argument `eps` to be a finite float"),
        ("eps = [true]\n", "Expected argument `eps` to be a float, but got True"),
        ("device = ''\n", "Expected argument `device` to be a non-empty string"),
        ("dataset_args = 'binary'\n", "Expected `dataset_args` to be a table"),
        # Several errors make one message; the unknown key comes first.
        ("seed = 'x'\nepoch = 3\n", "Unknown bench config key `epoch`. Did you mean `epochs`?; "),
    ],
)
def test_bad_values_name_the_key_and_the_file(tmp_path: Path, text: str, message: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value).startswith(f"{path}: ")
    assert message in str(info.value)


def test_unknown_train_key_hints_the_fields(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(write(tmp_path, "[train]\nbatchsize = 4\n"))
    assert "batch_size" in str(info.value.hint) and "poly_power" in str(info.value.hint)


@pytest.mark.parametrize(("text", "value"), [("false", False), ("no", False), ("on", True)])
def test_string_booleans_in_train_are_parsed_strictly(
    tmp_path: Path, text: str, value: bool
) -> None:
    config = load_config(write(tmp_path, f"[train]\namp = '{text}'\nbatch_size = 4\n"))
    assert config.train == {"amp": value, "batch_size": 4}  # stored parsed, not as text


def test_replace_and_construction_check_every_field() -> None:
    with pytest.raises(ConfigError, match=r"`epochs` to be an int >= 1, but got 0"):
        dataclasses.replace(BenchConfig(), epochs=0)
    with pytest.raises(ConfigError, match=r"Unknown bench config key `epoch`"):
        BenchConfig(epoch=3)  # type: ignore[call-arg]
    with pytest.raises(dataclasses.FrozenInstanceError):
        BenchConfig().epochs = 3  # type: ignore[misc]
    # The component lists and eps also take the flags' comma-separated text.
    config = BenchConfig(defenses="none, at", eps="0.02,0")  # type: ignore[arg-type]
    assert [d.name for d in config.defenses] == ["none", "at"] and config.eps == (0.0, 0.02)


# --------------------------------------------------------------------------- round trip
def test_to_dict_of_the_default_run_holds_every_key() -> None:
    """The exact form that results.json and the bench config hash are built from."""
    spec = {"args": {}, "label": ""}
    assert BenchConfig().to_dict() == {
        "out": "robustseg-runs/default",
        "dataset": "synthetic-indoor",
        "dataset_args": {},
        "data_root": None,
        "image_size": 64,
        "train_split": "train",
        "val_split": "val",
        "val_fraction": 0.1,
        "test_split": "test",
        "max_train_items": 0,
        "max_test_items": 0,
        "models": [{"name": "segformer", "args": {"variant": "b0"}, "label": "segformer"}],
        "defenses": [
            {**spec, "name": n, "label": n} for n in ("none", "at", "mixed-at", "hidden-at")
        ],
        "attacks": [{"name": "pgd", "args": {"steps": 10}, "label": "pgd"}],
        "eps": [0.0, 0.005, 0.01, 0.02, 0.05],
        "epochs": 5,
        "train": {},
        "eval_batch_size": 32,
        "max_memory": None,
        "device": "auto",
        "seed": 0,
        "strong": False,
        "strong_steps": None,
        "diagnostics": None,
        "patch_areas": [],
        "corruptions": [],
        "severities": [1, 2, 3, 4, 5],
        "certify": None,  # no part of the config hash while None
        "export": None,  # no part of the config hash (it changes no score)
    }
    # Every field, at its default or not: no key is left out.
    names = [f.name for f in dataclasses.fields(BenchConfig)]
    assert list(BenchConfig().to_dict()) == names
    strong = BenchConfig(strong=True, strong_steps=30, diagnostics=False)
    assert list(strong.to_dict()) == names
    assert from_mapping(json.loads(strong.to_json())) == strong
    threats = BenchConfig(patch_areas=[0.05], corruptions=["fog"], severities=[2])
    assert list(threats.to_dict()) == names
    assert from_mapping(json.loads(threats.to_json())) == threats
    certified = BenchConfig(certify={"sigma": [0.12, 0.25], "radii": [0, 0.25]})
    assert from_mapping(json.loads(certified.to_json())) == certified


def test_round_trip_through_json_and_pickle() -> None:
    config = from_mapping(
        {
            "out": "runs/r",
            "data_root": "data",
            "image_size": [48, 64],
            "models": [{"name": "segformer", "args": {"variant": "tiny"}, "label": "small"}],
            "defenses": [{"name": "hidden-at", "sweep": {"lam": [0.1, 1]}}],
            "attacks": ["pgd", "fgsm"],
            "eps": [0.03, 0],
            "train": {"batch_size": 4, "amp": "false"},
            "dataset_args": {"num_items": 8},
            "val_split": "",
        }
    )
    again = from_mapping(json.loads(config.to_json()))
    assert again == config and again.to_json() == config.to_json()
    assert pickle.loads(pickle.dumps(config)) == config  # worker processes receive it
    assert config.with_overrides(epochs=1) == dataclasses.replace(config, epochs=1)


# --------------------------------------------------------------------------- --quick
def test_quick_keeps_the_attacks_and_eps_a_config_names() -> None:
    named = from_mapping({"attacks": ["fgsm"], "eps": [0, 0.1], "epochs": 9})
    quick = quick_config(named)
    assert [a.name for a in quick.attacks] == ["fgsm"] and quick.eps == (0.0, 0.1)
    assert quick.epochs == 2 and quick.image_size == 48  # the size is always the preset's
    assert quick_keeps(named) == ["attacks", "eps"]
    only_attacks = quick_config(from_mapping({"attacks": ["fgsm"]}))
    assert only_attacks.eps == (0.0, 0.01, 0.03)
    default = quick_config()
    assert default.attacks == (ComponentSpec("pgd", {"steps": 3}),)
    assert default.out == Path("robustseg-runs/quick") and quick_keeps(BenchConfig()) == []


def test_cli_quick_with_a_config_keeps_its_attacks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path, "attacks = ['fgsm']\nepochs = 9\n")
    settings = bench_settings(path, {"epochs": 3}, quick=True)
    assert [a.name for a in settings.attacks] == ["fgsm"]
    assert settings.eps == (0.0, 0.01, 0.03) and settings.epochs == 3  # flags win over both
    assert "with the attacks of bench.toml" in capsys.readouterr().out
    assert bench_settings(None, {}, quick=True) == quick_config()


def test_cli_quick_does_not_hide_invalid_attack_arguments(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path, "[[attacks]]\nname = 'pgd'\nargs = { steps = 0 }\n")
    with pytest.raises(SystemExit) as info:
        main(["bench", str(path), "--quick", "--out", str(tmp_path / "o"), "--no-progress"])
    assert info.value.code == 1
    assert "Expected argument `steps` to be an int >= 1, but got 0" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_cli_image_size_takes_side_or_height_x_width(tmp_path: Path) -> None:
    flags = {"image_size": parse_image_size("32x48")}
    assert bench_settings(None, flags, quick=False).image_size == (32, 48)
    with pytest.raises(ConfigError, match="--image-size"):
        parse_image_size("32y48")


def test_cli_unknown_train_key_is_one_error_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path, "[train]\nbatchsize = 4\n")
    with pytest.raises(SystemExit) as info:
        main(["bench", str(path), "--out", str(tmp_path / "o"), "--no-progress"])
    assert info.value.code == 1
    err = capsys.readouterr().err
    assert err.startswith(
        f"Error: {path}: [train] unknown key `batchsize`. Did you mean `batch_size`?\n"
    )
    assert "Traceback" not in err and not (tmp_path / "o").exists()


@pytest.mark.parametrize(("key", "text"), [("eps", '"0.01"'), ("patch_areas", '"0.05,0.1"')])
def test_a_toml_text_for_an_array_key_is_refused(tmp_path: Path, key: str, text: str) -> None:
    """``eps = "0.01"`` was read as ``[0.01]``: in a file the value is an array (the
    comma-separated text is the CLI flags' form)."""
    path = tmp_path / "bench.toml"
    path.write_text(f"{key} = {text}\n")
    with pytest.raises(ConfigError, match=rf"bench.toml: Expected `{key}` to be a TOML array"):
        load_config(path)


def test_cli_model_arg_is_set_on_every_model_entry(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        "[[models]]\nname = 'segformer'\nargs = { variant = 'b0', pretrained = 'a' }\n"
        "[[models]]\nname = 'deeplabv3'\n",
    )
    settings = bench_settings(path, {}, quick=False, model_args=["pretrained=b", "depth=3"])
    assert [dict(m.args) for m in settings.models] == [
        {"variant": "b0", "pretrained": "b", "depth": 3},
        {"pretrained": "b", "depth": 3},
    ]
    assert bench_settings(path, {}, quick=False).models[0].args["pretrained"] == "a"
    with pytest.raises(ConfigError, match="--model-arg"):
        bench_settings(path, {}, quick=False, model_args=["pretrained"])


def test_cli_bench_refuses_a_model_arg_without_a_value(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as info:
        main(["bench", "--model-arg", "pretrained", "--out", str(tmp_path / "o"), "--no-progress"])
    assert info.value.code != 0
    assert "Expected `--model-arg` as key=value, but got 'pretrained'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
