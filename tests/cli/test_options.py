"""The option parsers shared by the CLI commands (robustseg.cli._options)."""

from __future__ import annotations

import pytest

from robustseg.cli._options import (
    parse_assignments,
    parse_attack_args,
    parse_eps,
    parse_image_size,
)
from robustseg.errors import ConfigError


def test_assignments_parse_json_literals_else_strings() -> None:
    parsed = parse_assignments(
        ["variant=tiny", "lam=1", 'layers=["a", "b"]', "flag=true", 'w={"x": 2}', "t=no"],
        option="--model-arg",
    )
    assert parsed == {
        "variant": "tiny",
        "lam": 1,
        "layers": ["a", "b"],
        "flag": True,
        "w": {"x": 2},
        "t": "no",
    }
    assert parse_assignments(None, option="--model-arg") == {}
    assert parse_assignments(["a=1", "a=2"], option="--model-arg") == {"a": 2}


@pytest.mark.parametrize("item", ["novalue", "=3", " =x"])
def test_assignments_refuse_items_without_key(item: str) -> None:
    with pytest.raises(ConfigError, match="`--dataset-arg` as key=value"):
        parse_assignments([item], option="--dataset-arg")


def test_image_size_is_side_or_h_x_w() -> None:
    assert parse_image_size(None) is None
    assert parse_image_size("64") == 64
    assert parse_image_size(" 48x64 ") == parse_image_size("48X64") == [48, 64]


@pytest.mark.parametrize("text", ["big", "48,64", "0", "48x0", "-3", "1x2x3", "", "4.5", "x64"])
def test_image_size_refuses_anything_else(text: str) -> None:
    with pytest.raises(ConfigError, match=r"`--image-size` as SIDE or HxW"):
        parse_image_size(text)


def test_eps_list() -> None:
    assert parse_eps("0, 0.005,0.01") == [0.0, 0.005, 0.01]
    assert parse_eps("1,") == [1.0]
    for text, message in (("0.01,2", r"in \[0, 1\]"), ("a", "comma-separated"), (",", "none")):
        with pytest.raises(ConfigError, match=message):
            parse_eps(text)
    with pytest.raises(ConfigError, match=r"in \[0, 1\]"):
        parse_eps("nan")


def test_attack_options_are_the_dedicated_attack_arguments() -> None:
    from robustseg.attacks.for_dataset import DEDICATED
    from robustseg.cli._options import _ATTACK_OPTIONS

    assert set(_ATTACK_OPTIONS) == set(DEDICATED)
    assert all(option == f"--{key}" for key, option in _ATTACK_OPTIONS.items())
    for key in DEDICATED:
        with pytest.raises(ConfigError, match=f"Expected `{key}` through `--{key}`"):
            parse_attack_args([f"{key}=1"])
    assert parse_attack_args(["norm=l2", "restarts=2"]) == {"norm": "l2", "restarts": 2}


def test_dataset_overrides_and_counts() -> None:
    from robustseg.cli._options import check_count, dataset_overrides

    assert dataset_overrides(None, None, None) == {}
    overrides = dataset_overrides(["image_size=8", "num_items=2"], "48x64", "/data")
    assert overrides == {"image_size": [48, 64], "num_items": 2, "root": "/data"}
    check_count(None, "--max-images")
    check_count(1, "--max-images")
    with pytest.raises(ConfigError, match=r"`--max-images` to be an int >= 1, but got -3"):
        check_count(-3, "--max-images")
