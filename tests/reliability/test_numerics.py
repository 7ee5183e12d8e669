"""Numerical robustness: NaN/inf logits and losses are reported, never scored or trained on.

- ``evaluate`` refuses to score NaN or infinite logits (clean or attacked) and names the
  images; attacks on NaN or constant logits raise ``AttackError`` with the images' indices.
- ``train`` stops at a non-finite loss with the epoch, the step, the loss terms and a hint.
- Mixed precision: steps the gradient scaler skips (inf/NaN gradients in float16) are
  counted per epoch in ``metrics.jsonl`` and logged; the counting is tested on CPU with
  ``GradScaler("cpu")``, the CUDA path in ``test_amp_on_cuda_records_skipped_steps``.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import nn

from robustseg import ATTACKS, DATASETS, DEFENSES, MODELS
from robustseg.bench import BenchConfig, ComponentSpec, run_bench
from robustseg.datasets.base import SegDataset
from robustseg.engine import TrainConfig, build_model, evaluate, train
from robustseg.errors import AttackError, NumericalError, RobustSegError
from robustseg.models import wrap_module
from robustseg.models.checkpoint import save_model


class Images(SegDataset):
    """Four 16x16 images: image ``i`` is filled with ``i / 4``; masks half 0, half 1."""

    splits = ("test",)

    def __init__(self) -> None:
        super().__init__("test", ("a", "b"))

    def __len__(self) -> int:
        return 4

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        if not 0 <= index < 4:
            raise IndexError(index)
        mask = torch.zeros(16, 16, dtype=torch.int64)
        mask[:, 8:] = 1
        return torch.full((3, 16, 16), index / 4), mask


class Poisoned(nn.Module):
    """A 1x1 conv whose logits become ``value`` for images brighter than ``threshold``."""

    def __init__(self, value: float, threshold: float = 0.6, everywhere: bool = False) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, 2, 1)
        self.value = value
        self.threshold = threshold
        self.everywhere = everywhere

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        logits = self.conv(x) + torch.linspace(0, 1, x.shape[-1], device=x.device)
        hit = (x.mean(dim=(1, 2, 3)) > self.threshold) | self.everywhere
        return torch.where(hit[:, None, None, None], torch.full_like(logits, self.value), logits)


def test_clean_evaluation_refuses_nan_logits_and_names_the_images() -> None:
    model = Poisoned(float("nan"))  # images 3 (0.75) only
    with pytest.raises(NumericalError, match=r"NaN logits for dataset images \[3\]") as err:
        evaluate(model, Images(), batch_size=2, device="cpu")
    assert "meaningless" in str(err.value) and err.value.hint
    with pytest.raises(NumericalError, match=r"infinite logits .*\[3\]"):
        evaluate(Poisoned(float("inf")), Images(), batch_size=4, device="cpu")
    # A healthy model on the same data is scored.
    assert evaluate(Poisoned(0.0, threshold=2.0), Images(), device="cpu").n_images == 4


@pytest.mark.parametrize("name", ["pgd", "fgsm", "segpgd", "cospgd"])
def test_attacks_report_nan_and_constant_logits(name: str) -> None:
    attack = ATTACKS.create(name, eps=0.01, **({"steps": 2} if name != "fgsm" else {}))
    with pytest.raises(AttackError, match=r"NaN.*dataset images 2\.\.3"):
        evaluate(Poisoned(float("nan"), threshold=0.4), Images(), attack=attack, batch_size=2)
    with pytest.raises(AttackError, match=r"constant logits.*dataset images 0\.\.1"):
        evaluate(
            Poisoned(1.0, everywhere=True), Images(), attack=attack, batch_size=2, device="cpu"
        )


@pytest.mark.slow
def test_cli_eval_of_a_diverged_checkpoint_reports_nan(tmp_path: Path) -> None:
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    with torch.no_grad():
        for param in model.parameters():
            param.fill_(float("nan"))
    path = save_model(model, tmp_path / "diverged.safetensors")
    env = {**os.environ, "ROBUSTSEG_NO_PLUGINS": "1"}
    for eps in ("0", "0.01"):
        proc = subprocess.run(
            [sys.executable, "-m", "robustseg", "eval", "--checkpoint", str(path),
             "--dataset", "synthetic-indoor", "--dataset-arg", "num_items=2",
             "--image-size", "32", "--eps", eps, "--steps", "1", "--no-progress"],
            capture_output=True, text=True, timeout=300, env=env,
        )  # fmt: skip
        assert proc.returncode == 1, proc.stdout + proc.stderr
        assert "Traceback" not in proc.stderr
        assert "NaN" in proc.stderr and "dataset images" in proc.stderr
        assert not list(tmp_path.glob("eval_*.json"))  # no results file with a meaningless mIoU


class NaNDefense:
    """A defense whose loss turns NaN at the second step (and stays finite before)."""

    def __init__(self) -> None:
        self.calls = 0

    def check_model(self, model: nn.Module) -> None:
        return None

    def describe(self) -> dict[str, Any]:
        return {"name": "nan-defense"}

    def loss(self, model: nn.Module, images: torch.Tensor, labels: torch.Tensor, **_: Any) -> Any:
        self.calls += 1
        ce = nn.functional.cross_entropy(model(images), labels, ignore_index=255)
        total = ce * (float("nan") if self.calls == 2 else 1.0)
        return total, {"ce": float(ce.detach()), "total": float(total.detach())}


def _data(n: int = 4) -> Any:
    return DATASETS.create("synthetic-indoor", split="train", image_size=32, num_items=n)


def test_training_stops_at_a_nan_loss_with_step_terms_and_hint(tmp_path: Path) -> None:
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    config = TrainConfig(epochs=2, batch_size=2, progress=False)
    with pytest.raises(NumericalError) as err:
        train(model, NaNDefense(), _data(), config=config, out_dir=tmp_path)
    text = str(err.value)
    assert "epoch 1, step 2" in text and "ce" in text and "nan" in text.lower()
    assert err.value.hint and "learning rate" in err.value.hint
    assert isinstance(err.value, RobustSegError)
    # Nothing of the diverged epoch was saved as a checkpoint.
    assert not (tmp_path / "last.safetensors").exists()


def test_bench_surfaces_a_model_that_is_nan_at_evaluation(tmp_path: Path) -> None:
    class NaNWhenEval(nn.Module):
        def __init__(self, num_classes: int) -> None:
            super().__init__()
            self.conv = nn.Conv2d(3, num_classes, 1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            out = self.conv(x)
            return out if self.training else out * float("nan")

    def factory(num_classes: int = 2) -> nn.Module:
        return wrap_module(NaNWhenEval(num_classes), num_classes)

    config = BenchConfig(
        out=tmp_path / "out",
        image_size=16,
        max_train_items=4,
        max_test_items=2,
        epochs=1,
        models=(ComponentSpec("nan-at-eval"),),
        defenses=(ComponentSpec("none"),),
        attacks=(ComponentSpec("fgsm"),),
        eps=(0.0, 0.01),
        dataset_args={"num_items": 4},
        train={"batch_size": 2},
        eval_batch_size=2,
    )
    with MODELS.scope():
        MODELS.register("nan-at-eval")(factory)
        with pytest.raises(NumericalError, match="NaN logits"):
            run_bench(config, progress=False)
    assert not (tmp_path / "out" / "results.json").exists() or all(
        cell.get("miou") is None
        for cell in json.loads((tmp_path / "out" / "results.json").read_text())["cells"]
    )


# --------------------------------------------------------------------------- mixed precision
def test_scaler_step_counts_skipped_steps_on_cpu() -> None:
    from robustseg.engine._optimization import scaler_step

    param = nn.Parameter(torch.full((4,), 1e-30))
    optimizer = torch.optim.SGD([param], lr=0.1)
    scaler = torch.amp.GradScaler("cpu", init_scale=2.0**16)
    # Finite loss, but d loss / d param * scale overflows float32: the scaler skips the step.
    loss = (param * 1e34).sum()
    assert torch.isfinite(loss)
    assert scaler_step(scaler, optimizer, loss) is True
    assert torch.equal(param.detach(), torch.full((4,), 1e-30))  # no update happened
    assert scaler.get_scale() < 2.0**16  # and the scale was lowered
    loss = (param * 2.0).sum()
    assert scaler_step(scaler, optimizer, loss) is False
    assert not torch.equal(param.detach(), torch.full((4,), 1e-30))
    # A disabled scaler (no AMP) never skips.
    plain = torch.amp.GradScaler("cpu", enabled=False)
    assert scaler_step(plain, optimizer, (param * 2.0).sum()) is False


def test_bfloat16_autocast_on_cpu_trains_and_records_no_skips(tmp_path: Path) -> None:
    config = TrainConfig(epochs=1, batch_size=2, amp=True, progress=False)
    model = build_model("segformer", variant="tiny", num_classes=2, seed=0)
    result = train(model, DEFENSES.create("none"), _data(), config=config, out_dir=tmp_path)
    record = result.history[0]
    assert record["skipped_steps"] == 0  # no scaler on CPU: nothing is ever skipped
    line = json.loads((tmp_path / "metrics.jsonl").read_text().splitlines()[0])
    assert line["skipped_steps"] == 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (float16 autocast)")
def test_amp_on_cuda_records_skipped_steps(tmp_path: Path, caplog) -> None:
    class BoostGradient(torch.autograd.Function):
        """Identity forward; the backward multiplies the (float16) gradient by 1e5."""

        @staticmethod
        def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
            return x.view_as(x)

        @staticmethod
        def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
            return grad * 1e5

    class Overflowing(nn.Module):
        """Finite logits and loss, but float16 gradients that overflow: steps are skipped."""

        def __init__(self, num_classes: int) -> None:
            super().__init__()
            self.conv = nn.Conv2d(3, num_classes, 1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return BoostGradient.apply(self.conv(x))

    model = wrap_module(Overflowing(2), 2)
    config = TrainConfig(epochs=1, batch_size=2, amp=True, device="cuda", progress=False)
    with caplog.at_level(logging.WARNING):
        result = train(model, DEFENSES.create("none"), _data(), config=config, out_dir=tmp_path)
    assert result.history[0]["skipped_steps"] >= 1
    assert "skipped" in caplog.text
