"""``robustseg attack`` end to end on tiny settings."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cli_exit import cli_exit_code as run
from PIL import Image

FRESH = [
    "attack",
    "--model", "segformer",
    "--model-arg", "variant=tiny",
    "--dataset", "synthetic-indoor",
    "--split", "test",
    "--dataset-arg", "image_size=40",
    "--dataset-arg", "num_items=3",
    "--steps", "2",
    "--batch-size", "2",
    "--no-progress",
]  # fmt: skip


def test_fresh_model(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "attack"
    assert run([*FRESH, "--eps", "0.05", "--num-images", "5", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "mIoU" in printed and "obstacle predicted free" in printed
    for folder in ("adversarial", "perturbation", "panels"):
        # --num-images 5 of a 3-item split: the 3 items.
        assert sorted(p.name for p in (out / folder).iterdir()) == [
            "00000.png",
            "00001.png",
            "00002.png",
        ]
    with Image.open(out / "adversarial" / "00000.png") as adv:
        assert adv.size == (40, 40) and adv.mode == "RGB"
    with Image.open(out / "panels" / "00000.png") as panel:
        assert panel.width > 4 * 40 and panel.height > 40
    with Image.open(out / "perturbation" / "00000.png") as pert:
        low, high = pert.getextrema()[0]
        assert low < 20 and high > 235  # amplified to the full range
    summary = json.loads((out / "summary.json").read_text())
    assert summary["attack"]["name"] == "pgd" and summary["attack"]["eps"] == 0.05
    assert summary["attack"]["steps"] == 2
    assert summary["num_images"] == 3 and len(summary["per_image"]) == 3
    assert summary["model"]["fresh"]["kwargs"] == {"variant": "tiny", "num_classes": 2}
    assert summary["adversarial"]["miou"] < summary["clean"]["miou"]
    for row in summary["per_image"]:
        assert row["linf"] <= 0.05 + 1e-6
        assert 0.0 <= row["clean_miou"] <= 1.0 and 0.0 <= row["adversarial_miou"] <= 1.0


def test_checkpoint_and_targeted_goal(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from robustseg.engine import build_model, save_model

    net = build_model("segformer", variant="tiny", num_classes=2, seed=1)
    checkpoint = save_model(
        net,
        tmp_path / "model.safetensors",
        metadata={"cli": {"dataset": "synthetic-indoor", "dataset_kwargs": {"image_size": 40}}},
    )
    out = tmp_path / "targeted"
    args = [
        "attack",
        "--checkpoint", str(checkpoint),
        "--attack", "segpgd",
        "--target", "obstacle-to-free",
        "--eps", "0.05",
        "--steps", "3",
        "--num-images", "2",
        "--dataset-arg", "num_items=2",
        "--out", str(out),
        "--no-progress",
    ]  # fmt: skip
    assert run(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["model"]["checkpoint"] == str(checkpoint)
    assert summary["dataset"]["kwargs"] == {"image_size": 40, "num_items": 2}
    assert summary["attack"]["target"] == "obstacle-to-free" and summary["attack"]["targeted"]
    # The goal: obstacles predicted as free space.
    assert summary["adversarial"]["obstacle_as_free"] > summary["clean"]["obstacle_as_free"]
    assert len(list((out / "panels").iterdir())) == 2


def test_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "x")
    assert run([*FRESH, "--attack", "pdg", "--out", out]) == 1
    assert "Did you mean 'pgd'" in capsys.readouterr().err
    assert run([*FRESH, "--attack", "ta:APGD", "--out", out]) == 1
    assert "does not work on dense segmentation logits" in capsys.readouterr().err
    assert run([*FRESH, "--eps", "2", "--out", out]) == 1
    assert "`eps` to be a float in [0, 1]" in capsys.readouterr().err
    assert run([*FRESH, "--attack", "fgsm", "--out", out]) == 1  # fgsm takes no steps
    assert "Unknown argument `steps`" in capsys.readouterr().err
    assert run([*FRESH, "--num-images", "0", "--out", out]) == 1
    assert "--num-images" in capsys.readouterr().err
    assert run([*FRESH, "--model-arg", "num_classes=5", "--out", out]) == 1
    assert "`--model-arg num_classes` to be the dataset's number of classes (2), but got 5" in (
        capsys.readouterr().err
    )
    assert run([*FRESH, "--attack-arg", "eps=0.5", "--out", out]) == 1  # the same in eval
    err = capsys.readouterr().err
    assert "Expected `eps` through `--eps`" in err and "Hint: use --eps for eps" in err
    assert run([*FRESH, "--attack-arg", "steps=4", "--out", out]) == 1
    assert "Expected `steps` through `--steps`" in capsys.readouterr().err
    assert run([*FRESH, "--batch-size", "-1", "--out", out]) == 1
    assert "`--batch-size` to be an int >= 1" in capsys.readouterr().err
    assert run([*FRESH, "--image-size", "40,40", "--out", out]) == 1
    assert "`--image-size` as SIDE or HxW" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_image_size_h_x_w_and_model_arg_with_checkpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "hw"
    args = [
        "attack", "--model-arg", "variant=tiny", "--attack", "fgsm",
        "--image-size", "32x40", "--dataset-arg", "num_items=1", "--no-progress",
    ]  # fmt: skip
    assert run([*args, "--out", str(out)]) == 0
    with Image.open(out / "adversarial" / "00000.png") as adv:
        assert adv.size == (40, 32)  # width, height
    summary = json.loads((out / "summary.json").read_text())
    assert summary["dataset"]["kwargs"]["image_size"] == [32, 40]
    capsys.readouterr()

    from robustseg.engine import build_model, save_model

    net = build_model("segformer", variant="tiny", num_classes=2, seed=1)
    checkpoint = save_model(net, tmp_path / "model.safetensors")
    code = run(["attack", "--checkpoint", str(checkpoint), "--model-arg", "variant=b0",
                "--out", str(tmp_path / "y")])  # fmt: skip
    assert code == 1
    assert "`--model-arg` only for a fresh --model" in capsys.readouterr().err
