"""Activation checkpointing: same gradients and BatchNorm statistics, fewer saved activations."""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F

from robustseg import MODELS
from robustseg.engine import build_model
from robustseg.errors import ConfigError
from robustseg.models import SegModel, wrap_module
from robustseg.models.activation_checkpointing import enable_activation_checkpointing


def _tiny(name: str) -> SegModel:
    return build_model(name, num_classes=2, seed=0, **MODELS.get(name).tiny_kwargs)


def _step(model: SegModel, images: torch.Tensor, labels: torch.Tensor) -> tuple[dict, int]:
    """Gradients of one train-mode CE step, and the bytes autograd saved for it."""
    saved = {"bytes": 0}

    def pack(tensor: torch.Tensor) -> torch.Tensor:
        saved["bytes"] += tensor.numel() * tensor.element_size()
        return tensor

    model.train()
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss = F.cross_entropy(model(images), labels)
    loss.backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return grads, saved["bytes"]


@pytest.mark.parametrize("name", ["segformer", "deeplabv3"])
def test_gradients_and_statistics_equal_with_less_saved(name: str) -> None:
    torch.manual_seed(0)
    images, labels = torch.rand(2, 3, 32, 32), torch.randint(0, 2, (2, 32, 32))
    plain = _tiny(name)
    checkpointed = copy.deepcopy(plain)
    paths = enable_activation_checkpointing(checkpointed)
    assert paths
    torch.manual_seed(1)
    grads, saved = _step(plain, images, labels)
    torch.manual_seed(1)
    grads_ckpt, saved_ckpt = _step(checkpointed, images, labels)
    assert grads.keys() == grads_ckpt.keys() and grads
    for key in grads:
        assert torch.allclose(grads[key], grads_ckpt[key], atol=1e-6, rtol=1e-5), key
    after = checkpointed.state_dict()
    for key, value in plain.state_dict().items():
        assert torch.equal(value, after[key]), key  # BatchNorm statistics updated once
    assert saved_ckpt < 0.8 * saved
    # Eval mode (attacks, evaluation) is untouched.
    plain.eval(), checkpointed.eval()
    with torch.no_grad():
        assert torch.equal(plain(images), checkpointed(images))


def test_a_model_without_encoder_is_refused() -> None:
    model = wrap_module(torch.nn.Conv2d(3, 2, 1), num_classes=2)
    with pytest.raises(ConfigError, match="`encoder` module"):
        enable_activation_checkpointing(model)
