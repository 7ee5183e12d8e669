"""benchmarks/pretrain.py: its saved directory is a pretrained model the bench entries load."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import torch

from robustseg.bench.config_file import load_config
from robustseg.bench.runner import run_bench
from robustseg.engine import build_model, load_model

ROOT = Path(__file__).resolve().parents[2]
CAMVID = ROOT.parent / "shared" / "data" / "camvid"
FINETUNE = ROOT / "benchmarks" / "camvid_finetune.toml"
needs_camvid = pytest.mark.skipif(
    not (CAMVID / "train").is_dir(), reason="CamVid not at ../shared/data/camvid"
)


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


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, Path]:
    """A tiny SegFormer pretrained by the script (1 epoch, 8 images at 32 px)."""
    script = _script()
    out = tmp_path_factory.mktemp("pretrain") / "run"
    done = script.pretrain(script.parse_args(_tiny_args(out)))
    assert done is not None
    assert done[1] == out / "pretrained"
    return done


@needs_camvid
def test_saved_directory_loads_in_the_model_entries_and_fine_tunes(
    pretrained: tuple[Any, Path],
) -> None:
    model, directory = pretrained
    config = json.loads((directory / "config.json").read_text())
    assert len(config["id2label"]) == 11 and config["id2label"]["3"] == "Road"
    pre = json.loads((directory / "preprocessor_config.json").read_text())
    assert pre["image_mean"] == pytest.approx(model.mean.flatten().tolist())
    assert pre["image_std"] == pytest.approx(model.std.flatten().tolist())

    x = torch.rand(2, 3, 32, 48, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        expected = model.eval()(x)
        for name, args in (
            ("segformer", {"pretrained": str(directory)}),
            ("transformers", {"source": str(directory)}),
        ):
            loaded = build_model(name, num_classes=11, **args).eval()
            assert torch.allclose(loaded.mean, model.mean), name
            torch.testing.assert_close(loaded(x), expected, msg=name)

        # Fine-tuning to binary free space: the 11-class head is replaced, the rest is kept.
        binary = build_model("segformer", num_classes=2, pretrained=str(directory)).eval()
        assert binary(x).shape == (2, 2, 32, 48)
    kept = model.state_dict()
    for key, value in binary.state_dict().items():
        if "classifier" in key:
            assert value.shape[0] == 2, key
        else:
            torch.testing.assert_close(value, kept[key], msg=key)


def test_finetune_config_is_the_papers_protocol_from_the_pretrained_directory() -> None:
    config = load_config(FINETUNE)
    args = _script().parse_args([])
    assert config.dataset == "camvid" and config.dataset_args == {"mode": "binary"}
    assert [m.name for m in config.models] == ["segformer"]
    assert config.models[0].args == {"pretrained": f"{args.out}/pretrained"}
    assert [d.name for d in config.defenses] == ["none", "at", "mixed-at", "hidden-at"]
    assert config.train["lr"] == 0.01 and config.train["weight_decay"] == 5e-4
    assert config.train["batch_size"] == 16 and config.eps == (0, 0.005, 0.01, 0.05)
    assert config.image_size == tuple(args.image_size)


@pytest.mark.slow
@needs_camvid
def test_finetune_bench_runs_from_the_pretrained_directory(
    pretrained: tuple[Any, Path], tmp_path: Path
) -> None:
    _, directory = pretrained
    overrides = {
        "out": str(tmp_path / "bench"),
        "data_root": str(CAMVID),
        "image_size": 32,
        "max_train_items": 8,
        "max_test_items": 4,
        "epochs": 1,
        "eps": [0, 0.01],
        "defenses": "none,hidden-at",
        "attacks": [{"name": "pgd", "args": {"steps": 1}}],
        "models": [{"name": "segformer", "args": {"pretrained": str(directory)}}],
        "train": {"batch_size": 4, "lr": 0.01, "weight_decay": 5e-4, "patience": 3},
    }
    results = run_bench(load_config(FINETUNE, overrides), progress=False)
    assert results.complete and len(results.cells) == 4
    assert sorted(t.defense for t in results.trainings) == ["hidden-at", "none"]
    # Each row's checkpoint rebuilds without the directory: a 2-class head on its encoder.
    for record in results.trainings:
        model, _ = load_model(tmp_path / "bench" / record.checkpoint)
        assert model(torch.rand(1, 3, 32, 32)).shape == (1, 2, 32, 32)
