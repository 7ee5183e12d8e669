"""``robustseg train`` and ``robustseg eval`` end to end on tiny settings."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from cli_exit import cli_exit_code as run

from robustseg.datasets.checkpoint_data import training_data_metadata
from robustseg.engine import build_model, load_model, read_metadata, save_model

TRAIN = [
    "train",
    "--model-arg", "variant=tiny",
    "--defense", "hidden-at",
    "--defense-arg", "lam=0.5",
    "--defense-arg", "layers=encoder.stage4",
    "--attack-arg", "steps=1",
    "--epochs", "1",
    "--image-size", "32",
    "--dataset-arg", "num_items=4",
    "--batch-size", "2",
    "--no-progress",
]  # fmt: skip


def test_train_then_eval(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert run([*TRAIN, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "best epoch 1" in printed and "hidden" in printed
    meta = read_metadata(out / "best.safetensors")
    assert meta["defense"]["lam"] == 0.5
    assert meta["defense"]["layers"] == {"encoder.stage4": 1.0}
    assert meta["defense"]["attack"]["steps"] == 1
    assert meta["cli"]["dataset"] == "synthetic-indoor"

    # The same command again resumes: nothing left to train.
    assert run([*TRAIN, "--out", str(out)]) == 0
    assert "ran 0 more" in capsys.readouterr().out

    results = tmp_path / "eval.json"
    code = run(
        [
            "eval",
            "--checkpoint", str(out / "best.safetensors"),
            "--split", "test",
            "--eps", "0,0.01",
            "--steps", "1",
            "--max-images", "3",
            "--out", str(results),
            "--no-progress",
        ]
    )  # fmt: skip
    assert code == 0
    printed = capsys.readouterr().out
    assert "clean" in printed and "0.01" in printed
    document = json.loads(results.read_text())
    assert [row["eps"] for row in document["results"]] == [0.0, 0.01]
    assert document["results"][0]["attack"] is None
    assert document["results"][1]["attack"]["name"] == "pgd"
    assert document["results"][1]["attack"]["steps"] == 1
    assert all(row["n_images"] == 3 for row in document["results"])
    assert document["dataset"]["kwargs"]["image_size"] == 32  # taken from the training run


def test_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert run([*TRAIN, "--out", str(out), "--defense-arg", "lam=-1"]) == 1
    assert "`lam`" in capsys.readouterr().err
    assert run([*TRAIN, "--out", str(out), "--defense-arg", "layers=encoder.stage9"]) == 1
    assert "encoder.stage9" in capsys.readouterr().err
    assert not (out / "last.safetensors").exists()
    assert run(["eval", "--checkpoint", str(tmp_path / "none.safetensors")]) == 1
    assert "does not exist" in capsys.readouterr().err


@pytest.fixture
def checkpoint(tmp_path: Path) -> Path:
    """A fresh tiny model saved as `robustseg train` saves one (its data recorded)."""
    net = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    meta = training_data_metadata("synthetic-indoor", {"image_size": 32, "num_items": 3})
    return save_model(net, tmp_path / "model.safetensors", metadata=meta)


EVAL_ERRORS = {
    "eps-in-attack-arg": (["--attack-arg", "eps=0.5"], "Expected `eps` through `--eps`"),
    "steps-in-attack-arg": (["--attack-arg", "steps=2"], "Expected `steps` through `--steps`"),
    "seed-in-attack-arg": (["--attack-arg", "seed=2"], "Expected `seed` through `--seed`"),
    "max-images-negative": (["--max-images", "-3"], "Expected `--max-images` to be an int >= 1"),
    "max-images-zero": (["--max-images", "0"], "Expected `--max-images` to be an int >= 1"),
    "batch-size-zero": (["--batch-size", "0"], "Expected `--batch-size` to be an int >= 1"),
    "image-size-comma": (["--image-size", "32,32"], "`--image-size` as SIDE or HxW"),
    "unknown-attack": (["--attack", "pdg"], "Did you mean 'pgd'"),
}


@pytest.mark.parametrize("case", sorted(EVAL_ERRORS))
def test_eval_bad_input_is_one_error_line(
    case: str, checkpoint: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    extra, message = EVAL_ERRORS[case]
    args = ["eval", "--checkpoint", str(checkpoint), "--eps", "0,0.01", "--no-progress"]
    assert run([*args, *extra]) == 1
    err = capsys.readouterr().err
    assert err.startswith("Error: ") and message in err, err
    assert err.count("\n") == 2 and "\nHint: " in err


def test_eval_image_size_target_and_max_images(
    checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    results = tmp_path / "eval.json"
    args = [
        "eval", "--checkpoint", str(checkpoint),
        "--image-size", "32x40",
        "--eps", "0,0.02",
        "--attack", "segpgd", "--steps", "1", "--target", "obstacle-to-free",
        "--attack-arg", "norm=linf",
        "--max-images", "2",
        "--out", str(results),
        "--no-progress",
    ]  # fmt: skip
    assert run(args) == 0
    assert "(2 images)" in capsys.readouterr().out
    document = json.loads(results.read_text())
    assert document["dataset"]["kwargs"] == {"image_size": [32, 40], "num_items": 3}
    assert document["dataset"]["subset"] == 2
    attacked = document["results"][1]["attack"]
    assert attacked["target"] == "obstacle-to-free" and attacked["free_class"] == 1
    assert attacked["steps"] == 1 and attacked["eps"] == 0.02
    assert all(row["n_images"] == 2 for row in document["results"])


def test_train_optimizer_schedule_and_freeze(tmp_path: Path) -> None:
    out = tmp_path / "tuned"
    base = [
        "train", "--model-arg", "variant=tiny", "--epochs", "1", "--image-size", "32",
        "--dataset-arg", "num_items=4", "--batch-size", "2", "--no-progress", "--seed", "0",
        "--val-split", "none",
    ]  # fmt: skip
    tuning = ["--optimizer", "adamw", "--schedule", "constant", "--lr", "0.01"]
    freeze = ["--freeze", "encoder.stage1,encoder.stage2", "--freeze", "encoder.stage3"]
    assert run([*base, *tuning, *freeze, "--out", str(out)]) == 0
    config = read_metadata(out / "last.safetensors")["train_config"]
    assert config["optimizer"] == "adamw" and config["schedule"] == "constant"
    assert config["freeze"] == ["encoder.stage1", "encoder.stage2", "encoder.stage3"]
    # The frozen stages keep their initial weights; the head learns.
    fresh = build_model("segformer", variant="tiny", num_classes=2, seed=0).state_dict()
    trained = load_model(out / "last.safetensors")[0].state_dict()
    stage1 = [k for k in fresh if k.startswith("net.segformer.stages.0.")]
    assert stage1 and all(torch.equal(fresh[k], trained[k]) for k in stage1)
    assert any(not torch.equal(fresh[k], trained[k]) for k in fresh if "head" in k)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--optimizer", "adamm"], "adamw"),
        (["--schedule", "cosin"], "cosine"),
        (["--freeze", "encoder.stage9"], "encoder.stage9"),
    ],
)
def test_train_bad_tuning_is_one_error_line(
    extra: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bad"
    assert run([*TRAIN, "--out", str(out), *extra]) == 1
    err = capsys.readouterr().err
    assert err.startswith("Error: ") and message in err, err
    assert not (out / "last.safetensors").exists()
