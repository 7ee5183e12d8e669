"""benchmarks/pretrain.py: its saved directory is a pretrained model the bench entries load."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import pytest
import torch

from robustseg.engine import build_model

ROOT = Path(__file__).resolve().parents[2]
CAMVID = ROOT.parent / "shared" / "data" / "camvid"


def _script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("pretrain", ROOT / "benchmarks" / "pretrain.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _tiny_args(out: Path) -> list[str]:
    return [
        "--data-root", str(CAMVID), "--out", str(out), "--variant", "tiny",
        "--image-size", "32", "--epochs", "1", "--batch-size", "4",
        "--max-train-items", "8", "--max-val-items", "4",
    ]  # fmt: skip


def test_skips_cleanly_without_data(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    script = _script()
    out = tmp_path / "out"
    assert script.main(["--data-root", str(tmp_path / "missing"), "--out", str(out)]) == 0
    assert "skipped: CamVid not found" in capsys.readouterr().out
    assert not out.exists()


@pytest.mark.skipif(not (CAMVID / "train").is_dir(), reason="CamVid not at ../shared/data/camvid")
def test_saved_directory_loads_in_the_model_entries_and_fine_tunes(tmp_path: Path) -> None:
    script = _script()
    done = script.pretrain(script.parse_args(_tiny_args(tmp_path / "run")))
    assert done is not None
    pretrained, directory = done
    assert directory == tmp_path / "run" / "pretrained"
    config = json.loads((directory / "config.json").read_text())
    assert len(config["id2label"]) == 11 and config["id2label"]["3"] == "Road"
    pre = json.loads((directory / "preprocessor_config.json").read_text())
    assert pre["image_mean"] == pytest.approx(pretrained.mean.flatten().tolist())
    assert pre["image_std"] == pytest.approx(pretrained.std.flatten().tolist())

    x = torch.rand(2, 3, 32, 48, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        expected = pretrained.eval()(x)
        for name, args in (
            ("segformer", {"pretrained": str(directory)}),
            ("transformers", {"source": str(directory)}),
        ):
            loaded = build_model(name, num_classes=11, **args).eval()
            assert torch.allclose(loaded.mean, pretrained.mean), name
            torch.testing.assert_close(loaded(x), expected, msg=name)

    # Fine-tuning to binary free space: the 11-class head is replaced, the rest is kept.
    binary = build_model("segformer", num_classes=2, pretrained=str(directory)).eval()
    assert binary(x).shape == (2, 2, 32, 48)
    kept = pretrained.state_dict()
    for key, value in binary.state_dict().items():
        if "classifier" in key:
            assert value.shape[0] == 2, key
        else:
            torch.testing.assert_close(value, kept[key], msg=key)
