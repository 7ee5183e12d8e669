"""Attacks under mixed precision: the ``amp`` option (bf16 on CPU; fp16 refused off CUDA)."""

from __future__ import annotations

import pytest
import torch
from attack_helpers import NUM_CLASSES, make_batch, make_tiny

from robustseg import ATTACKS
from robustseg.errors import ConfigError
from robustseg.metrics import confusion_matrix, mean_iou

#: The documented tolerance: attacked mIoU under bf16 within 2 points of float32.
MIOU_TOLERANCE = 0.02
GRADIENT_ATTACKS = ("pgd", "fgsm", "bim", "segpgd", "cospgd")


def _self_labelled(batch: int = 3) -> tuple[torch.nn.Module, torch.Tensor, torch.Tensor]:
    """A tiny model, images and the model's own clean predictions as labels (mIoU 1)."""
    model = make_tiny()
    images, _ = make_batch(batch, height=48, width=48)
    with torch.no_grad():
        labels = model(images).argmax(dim=1)
    return model, images, labels


def _miou(model: torch.nn.Module, images: torch.Tensor, labels: torch.Tensor) -> float:
    with torch.no_grad():
        pred = model(images).argmax(dim=1)
    return float(mean_iou(confusion_matrix(pred, labels, NUM_CLASSES, 255)))


@pytest.mark.parametrize("name", GRADIENT_ATTACKS)
def test_bf16_result_stays_in_the_fp32_eps_ball(name: str) -> None:
    model, images, labels = _self_labelled()
    eps = 0.03
    adv = ATTACKS.create(name, eps=eps, amp="bf16")(model, images, labels)
    assert adv.dtype == torch.float32
    assert float((adv - images).abs().max()) <= eps + 1e-7
    assert float(adv.min()) >= 0.0 and float(adv.max()) <= 1.0
    assert not torch.equal(adv, images)


def test_bf16_attacked_miou_within_tolerance_of_fp32() -> None:
    model, images, labels = _self_labelled(4)
    clean = _miou(model, images, labels)
    for eps in (0.01, 0.03):
        full = _miou(model, ATTACKS.create("pgd", eps=eps)(model, images, labels), labels)
        half = _miou(
            model, ATTACKS.create("pgd", eps=eps, amp="bf16")(model, images, labels), labels
        )
        assert full < clean - 0.05  # the attack does something at this eps
        assert abs(half - full) <= MIOU_TOLERANCE, (eps, full, half)


def test_amp_runs_the_model_in_bf16_and_keeps_the_contract() -> None:
    model, images, labels = _self_labelled()
    seen: list[torch.dtype] = []
    model.conv1.register_forward_hook(lambda _m, _i, out: seen.append(out.dtype))
    attack = ATTACKS.create("pgd", eps=0.02, steps=3, amp="bf16", seed=5)
    first = attack(model, images, labels, sample_ids=[0, 1, 2])
    assert set(seen) == {torch.bfloat16}
    assert not model.training
    assert all(p.grad is None and p.requires_grad for p in model.parameters())
    again = attack(model, images, labels, sample_ids=[0, 1, 2])
    assert torch.equal(first, again)
    seen.clear()
    ATTACKS.create("pgd", eps=0.02, steps=3)(model, images, labels)
    assert set(seen) == {torch.float32}  # no autocast left behind, none by default


def test_amp_is_always_described() -> None:
    plain = ATTACKS.create("pgd", eps=0.01)
    assert plain.describe()["amp"] is None
    described = ATTACKS.create("pgd", eps=0.01, amp="BF16").describe()
    assert described["amp"] == "bf16"
    assert {k: v for k, v in described.items() if k != "amp"} == {
        k: v for k, v in plain.describe().items() if k != "amp"
    }
    assert ATTACKS.create("pgd", eps=0.01, amp="none").describe() == plain.describe()


@pytest.mark.parametrize("value", ["fp8", "float16", True, 16])
def test_bad_amp_values_are_refused(value: object) -> None:
    with pytest.raises(ConfigError, match="`amp`"):
        ATTACKS.create("pgd", amp=value)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal off CUDA")
def test_fp16_refused_on_cpu() -> None:
    model, images, labels = _self_labelled()
    attack = ATTACKS.create("pgd", eps=0.01, steps=2, amp="fp16")
    with pytest.raises(ConfigError, match="CUDA device for amp='fp16'"):
        attack(model, images, labels)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="fp16 autocast needs CUDA")
def test_fp16_on_cuda_stays_in_the_ball() -> None:
    model, images, labels = _self_labelled()
    model, images, labels = model.cuda(), images.cuda(), labels.cuda()
    adv = ATTACKS.create("pgd", eps=0.01, amp="fp16")(model, images, labels)
    assert adv.dtype == torch.float32
    assert float((adv - images).abs().max()) <= 0.01 + 1e-7
