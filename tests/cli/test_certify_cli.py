"""``robustseg certify`` end to end: a checkpoint certified on 4 images with --image, the
summary equal to ``robustseg.certify`` on the same images, and one clear error per bad
option."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_exit import cli_exit_code as run
from PIL import Image

from robustseg.certify import certified_scores, certify
from robustseg.datasets.checkpoint_data import training_data_metadata
from robustseg.engine import build_model, save_model
from robustseg.registry import DATASETS
from robustseg.visualize import _GAP, ABSTAIN_COLOUR, FREE_COLOUR, PALETTE, certificate_overlay

DATA = {"image_size": 32, "num_items": 4}
SETTINGS = ["--n0", "4", "--n", "32", "--alpha", "0.01", "--sigma", "0.25"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "model.safetensors"
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    meta = training_data_metadata("synthetic-indoor", DATA)
    save_model(model, path, metadata=meta)
    return path


def test_certify_a_checkpoint_with_images(checkpoint: Path, tmp_path: Path) -> None:
    out = tmp_path / "cert"
    argv = ["certify", "--checkpoint", str(checkpoint), "--out", str(out), *SETTINGS]
    argv += ["--radius", "0", "--radius", "0.05", "--num-images", "4", "--image", "--device", "cpu"]
    assert run(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["radii"] == [0.0, 0.05] and summary["num_images"] == 4
    assert summary["certifier"] == {
        "name": "segcertify", "sigma": 0.25, "n0": 4, "n": 32, "alpha": 0.01,
        "correction": "holm",
    }  # fmt: skip
    data = DATASETS.create("synthetic-indoor", split="test", **DATA)
    from robustseg.engine import load_model

    model, _ = load_model(checkpoint)
    images = torch.stack([data[i][0] for i in range(4)])
    labels = torch.stack([data[i][1] for i in range(4)])
    result = certify(
        model.eval(), images, sigma=0.25, n0=4, n=32, alpha=0.01, radius=[0.0, 0.05],
        sample_ids=[0, 1, 2, 3],
    )  # fmt: skip
    smoothed = result.smoothed_confusion(labels).sum(dim=0)
    for row, counts in zip(summary["scores"], result.confusion(labels), strict=True):
        expected = certified_scores(
            counts.sum(dim=0), radius=row["radius"], smoothed=smoothed,
            class_names=data.class_names, free_class=data.free_class,
        )  # fmt: skip
        assert row["abstain_rate"] == expected.abstain_rate
        assert row["certified_obstacle_as_free"] == expected.certified_obstacle_as_free
    panels = sorted((out / "panels").glob("*.png"))
    assert [p.name for p in panels] == [f"{i:05d}.png" for i in range(4)]
    drawn = np.asarray(Image.open(panels[0]).convert("RGB"))
    assert drawn.shape[1] > 5 * 160  # image, truth, smoothed and one tile per radius
    scale = 5  # 32 px tiles enlarged to 160
    assert drawn.shape[1] == 5 * 32 * scale + 4 * _GAP  # image, truth, smoothed, two radii
    tile = drawn[-32 * scale :: scale, -32 * scale :: scale]  # the last tile: R=0.05
    expected_tile = certificate_overlay(images[0], result.predictions[1, 0], 2, free_class=1)
    np.testing.assert_array_equal(tile, expected_tile)


def test_the_overlay_colours_free_obstacle_and_abstained_pixels() -> None:
    image = torch.zeros(3, 1, 3)
    drawn = certificate_overlay(image, torch.tensor([[1, 0, 255]]), 2, free_class=1, opacity=1)
    assert [tuple(c) for c in drawn[0]] == [FREE_COLOUR, PALETTE[0], ABSTAIN_COLOUR]


@pytest.mark.parametrize(
    ("option", "value", "named"),
    [
        ("--sigma", "0", "`--sigma`"),
        ("--n0", "0", "`--n0`"),
        ("--n", "0", "`--n`"),
        ("--alpha", "1.5", "`--alpha`"),
        ("--radius", "-0.1", "`--radius`"),
        ("--correction", "holmes", "`--correction`"),
        ("--num-images", "0", "--num-images"),
    ],
)
def test_a_bad_option_is_one_error_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], option: str, value: str, named: str
) -> None:
    assert run(["certify", "--out", str(tmp_path), option, value]) == 1
    err = capsys.readouterr().err
    assert err.startswith("Error: ") and named in err.splitlines()[0]
    assert not (tmp_path / "summary.json").exists()
