"""``--max-memory`` and ``--sliding-window`` of ``robustseg eval`` and ``robustseg attack``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cli_exit import cli_exit_code as run

from robustseg.datasets.checkpoint_data import training_data_metadata
from robustseg.engine import build_model, save_model


@pytest.fixture
def checkpoint(tmp_path: Path) -> Path:
    net = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    meta = training_data_metadata("synthetic-indoor", {"image_size": 32, "num_items": 3})
    return save_model(net, tmp_path / "model.safetensors", metadata=meta)


def _eval(checkpoint: Path, out: Path, *extra: str) -> dict:
    args = [
        "eval", "--checkpoint", str(checkpoint), "--image-size", "48",
        "--eps", "0,0.02", "--steps", "1", "--batch-size", "3",
        "--out", str(out), "--no-progress", *extra,
    ]  # fmt: skip
    assert run(args) == 0
    return json.loads(out.read_text())


@pytest.mark.slow  # three evaluations: ~14 s alone, more on a loaded machine
def test_eval_with_a_budget_and_a_sliding_window(checkpoint: Path, tmp_path: Path) -> None:
    window = ["--sliding-window", "32,16"]
    whole = _eval(checkpoint, tmp_path / "whole.json", *window)
    split = _eval(checkpoint, tmp_path / "split.json", *window, "--max-memory", "1KiB")
    plain = _eval(checkpoint, tmp_path / "plain.json")
    default = _eval(checkpoint, tmp_path / "default.json", "--sliding-window", "32x40")
    assert whole["sliding_window"] == {"crop": [32, 32], "stride": [16, 16]}
    assert default["sliding_window"] == {"crop": [32, 40], "stride": [22, 27]}  # 2/3, up
    assert "sliding_window" not in plain
    # One-image micro-batches score exactly what whole batches score, clean and attacked.
    for a, b in zip(whole["results"], split["results"], strict=True):
        assert a["confusion"] == b["confusion"] and a["per_image_miou"] == b["per_image_miou"]
    # The windows over 48 px images (32 px crops) predict differently from one whole pass.
    assert whole["results"][0]["confusion"] != plain["results"][0]["confusion"]


def test_attack_with_a_sliding_window(checkpoint: Path, tmp_path: Path) -> None:
    out = tmp_path / "attack"
    args = [
        "attack", "--checkpoint", str(checkpoint), "--image-size", "48", "--out", str(out),
        "--num-images", "2", "--steps", "1", "--eps", "0.02", "--sliding-window", "32",
        "--no-progress",
    ]  # fmt: skip
    assert run(args) == 0
    assert len(list((out / "adversarial").glob("*.png"))) == 2


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--max-memory", "4 lots"], "Expected argument `--max-memory` to be a positive"),
        (["--max-memory", "0"], "Expected argument `--max-memory` to be a positive"),
        (["--sliding-window", "32,16,8"], "`--sliding-window` as CROP or CROP,STRIDE"),
        (["--sliding-window", "abc"], "`--sliding-window` as CROP or CROP,STRIDE"),
        (["--sliding-window", "16,32"], "no larger than `crop`"),
        # A crop smaller than the network takes, and one whose padded window fills no memory.
        (["--sliding-window", "16"], "The model cannot predict a 16x16 window of `--sliding-"),
        (["--sliding-window", "16x"], "`--sliding-window` as CROP or CROP,STRIDE"),
        (["--sliding-window", "x16"], "`--sliding-window` as CROP or CROP,STRIDE"),
        (["--sliding-window", "100000"], "one 100000x100000 window needs at least"),
    ],
)
def test_bad_values_are_one_error_line(
    extra: list[str], message: str, checkpoint: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["eval", "--checkpoint", str(checkpoint), "--eps", "0", "--no-progress", *extra]
    assert run(args) == 1
    err = capsys.readouterr().err
    assert err.startswith("Error: ") and message in err, err


def _attack(checkpoint: Path, out: Path, *extra: str) -> dict:
    args = [
        "attack", "--checkpoint", str(checkpoint), "--image-size", "32", "--out", str(out),
        "--num-images", "3", "--batch-size", "3", "--steps", "1", "--eps", "0.02",
        "--no-progress", *extra,
    ]  # fmt: skip
    assert run(args) == 0
    return json.loads((out / "summary.json").read_text())


def test_attack_with_a_budget_scores_the_same(checkpoint: Path, tmp_path: Path) -> None:
    whole = _attack(checkpoint, tmp_path / "whole")
    split = _attack(checkpoint, tmp_path / "split", "--max-memory", "1KiB")
    assert whole["clean"] == split["clean"] and whole["adversarial"] == split["adversarial"]


def test_run_attack_runs_micro_batches_under_the_budget() -> None:
    from robustseg import ATTACKS, DATASETS
    from robustseg.inspection.attack_run import run_attack

    data = DATASETS.create("synthetic-indoor", split="test", image_size=32, num_items=3)
    model = build_model("segformer", variant="tiny", num_classes=data.num_classes, seed=0)
    runs = {}
    for budget in (None, "1KiB"):
        batches: list[int] = []
        hook = model.register_forward_pre_hook(
            lambda _m, args, seen=batches: seen.append(int(args[0].shape[0]))
        )
        attack = ATTACKS.create("fgsm", eps=0.02, seed=0)
        runs[budget] = run_attack(
            model, data, attack, num_images=3, batch_size=3, max_memory=budget
        )
        hook.remove()
        assert max(batches) == (3 if budget is None else 1)
    assert runs[None].scores() == runs["1KiB"].scores()
