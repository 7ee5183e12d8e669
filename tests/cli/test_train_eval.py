"""``robustseg train`` and ``robustseg eval`` end to end on tiny settings."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from robustseg.cli.app import main
from robustseg.engine import read_metadata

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


def run(args: list[str]) -> int:
    try:
        main(args)
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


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
