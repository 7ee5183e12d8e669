"""``robustseg attack`` with fitted attacks: fitted on one split, saved, applied to another,
and loaded again with --fitted."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from cli_exit import cli_exit_code as run
from PIL import Image

from robustseg.attacks.fitted_files import load_fitted

pytest.importorskip("kornia")

BASE = [
    "attack",
    "--model", "segformer",
    "--model-arg", "variant=tiny",
    "--dataset", "synthetic-indoor",
    "--dataset-arg", "image_size=32",
    "--dataset-arg", "num_items=4",
    "--batch-size", "2",
    "--num-images", "4",
    "--fit-images", "4",
    "--no-progress",
]  # fmt: skip


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def test_patch_is_fitted_on_the_train_split_saved_and_loaded_again(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    first = tmp_path / "first"
    args = ["--attack", "patch", "--attack-arg", "area=0.1", "--steps", "3"]
    assert run([*BASE, *args, "--target", "free-to-obstacle", "--out", str(first)]) == 0
    printed = capsys.readouterr().out
    assert "covered" in printed and "fitted state" in printed
    fit = _summary(first)["fit"]
    assert fit["fitted_on"] == {"split": "train", "images": 4}
    assert fit["fit"]["steps"] == 3 and fit["fit"]["images"] >= 4
    assert 0 < fit["mean_coverage"] < 1 and fit["skipped"] >= 0
    state = first / "fitted" / "patch.safetensors"
    patch = load_fitted(state)
    assert patch.target == "free-to-obstacle" and patch.area == 0.1
    with Image.open(first / "fitted" / "patch.png") as png:
        side = patch.perturbation.shape[-1]
        assert png.size == (side, side) and png.mode == "RGB"
    # Applied again from the saved state: the same test scenes as the first run.
    again = tmp_path / "again"
    assert run([*BASE, "--attack", "patch", "--fitted", str(state), "--out", str(again)]) == 0
    assert "fitted_on" not in _summary(again)["fit"]
    for name in ("00000.png", "00003.png"):
        with (
            Image.open(first / "adversarial" / name) as a,
            Image.open(again / "adversarial" / name) as b,
        ):
            assert a.tobytes() == b.tobytes()
    assert _summary(again)["adversarial"] == _summary(first)["adversarial"]


def test_the_fit_leaves_the_model_as_it_was(tmp_path: Path) -> None:
    """A fitted attack is fitted in eval mode: BatchNorm statistics of the model attacked
    are not updated by the fit, so the clean scores match a run without any fit."""
    fitted, plain = tmp_path / "fitted", tmp_path / "plain"
    assert run([*BASE, "--attack", "universal", "--steps", "3", "--out", str(fitted)]) == 0
    assert run([*BASE, "--attack", "fgsm", "--out", str(plain)]) == 0
    assert _summary(fitted)["clean"] == _summary(plain)["clean"]
    delta = load_fitted(fitted / "fitted" / "universal.safetensors").perturbation
    assert float(delta.abs().max()) <= 0.01 + 1e-6 and torch.count_nonzero(delta) > 0
    assert (fitted / "fitted" / "universal.png").is_file()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--attack", "pgd", "--fitted", "{state}"], "only with a fitted attack"),
        (["--attack", "universal", "--fitted", "{state}"], "holds 'patch'"),
        (
            ["--attack", "patch", "--fitted", "{state}", "--attack-arg", "area=0.2"],
            "no --attack-arg",
        ),
        (["--attack", "patch", "--fitted", "{state}", "--eps", "0.03"], "no --eps with --fitted"),
        (["--attack", "patch", "--fitted", "{missing}"], "Cannot read the sidecar"),
        (["--attack", "patch", "--fit-images", "0"], "--fit-images"),
    ],
)
def test_bad_fitted_input_is_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    saved = tmp_path / "saved"
    assert run([*BASE, "--attack", "patch", "--steps", "1", "--out", str(saved)]) == 0
    capsys.readouterr()
    state = str(saved / "fitted" / "patch.safetensors")
    filled = [a.format(state=state, missing=str(tmp_path / "none.safetensors")) for a in extra]
    assert run([*BASE, *filled, "--out", str(tmp_path / "bad")]) != 0
    assert message in capsys.readouterr().err
