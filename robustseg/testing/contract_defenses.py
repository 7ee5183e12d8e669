"""The defense contract, checked for every selected entry of ``DEFENSES``.

A defense that trains (``trains = True``) turns a batch into a finite scalar loss equal to
``logs["total"]`` with float logs, leaves the model's mode (and a submodule the user froze
in eval mode) as it was, gives finite, non-zero gradients, and does not override
``Defense.loss`` (it implements ``objective``). Every defense's ``describe()`` is JSON and
names every argument of its ``__init__`` resolved (defaults included) and its training
attack's own ``describe()``: the bench keys its cache on it. The model is a tiny SegFormer
(2 classes) and the batch three 32x32 ``synthetic-indoor`` images.
"""

from __future__ import annotations

import inspect
import json

import pytest
import torch
from torch import nn

from robustseg import DATASETS, DEFENSES, MODELS
from robustseg.defenses import Defense
from robustseg.testing.expect import expect
from robustseg.testing.selection import contract_names

__all__ = [
    "ALL",
    "TRAINING",
    "defense_batch",
    "test_describe_names_every_argument_resolved",
    "test_implements_objective_not_loss",
    "test_training_contract",
    "tiny_segformer",
]

ALL = contract_names("defenses")
#: The selected defenses that are training objectives (``as-is`` is not).
TRAINING = [name for name in ALL if getattr(DEFENSES.get(name), "trains", True)]
# No dropout / drop-path: train-mode forwards are deterministic.
_DETERMINISTIC = {"drop_path_rate": 0.0, "classifier_dropout_prob": 0.0}


def tiny_segformer(seed: int = 0) -> nn.Module:
    """A tiny SegFormer for 2 classes, initialised from ``seed``, in train mode."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = MODELS.create("segformer", variant="tiny", num_classes=2, config=_DETERMINISTIC)
    return model.train()


@pytest.fixture(scope="module")
def defense_batch() -> tuple[torch.Tensor, torch.Tensor]:
    """Three 32x32 ``synthetic-indoor`` test images, some pixels ignored."""
    data = DATASETS.create("synthetic-indoor", split="test", image_size=32, num_items=3, seed=3)
    images = torch.stack([data[i][0] for i in range(3)])
    labels = torch.stack([data[i][1] for i in range(3)])
    labels[0, :4, :4] = 255
    return images, labels


@pytest.mark.parametrize("name", TRAINING)
@pytest.mark.parametrize("start_training", [True, False])
def test_training_contract(
    name: str, start_training: bool, defense_batch: tuple[torch.Tensor, torch.Tensor]
) -> None:
    images, labels = defense_batch
    model = tiny_segformer()
    model.train(start_training)
    frozen = model.get_submodule("net.decode_head.batch_norm")  # the user froze it: it stays
    frozen.eval()
    defense = DEFENSES.create(name)
    expect(defense.name == name, f"'{name}' has name {defense.name!r}")
    loss, logs = defense.loss(model, images, labels, sample_ids=[0, 1, 2])
    expect(loss.ndim == 0 and torch.isfinite(loss), f"'{name}' gave no finite scalar loss")
    expect(isinstance(logs, dict) and "total" in logs, f"'{name}' logs lack 'total'")
    expect(all(isinstance(v, float) for v in logs.values()), f"'{name}' logs non-floats")
    expect(
        logs["total"] == pytest.approx(float(loss.detach()), rel=1e-5),
        f"'{name}': logs['total'] {logs['total']} is not the loss {float(loss.detach())}",
    )
    expect(model.training == start_training, f"'{name}' left the model in another mode")
    expect(not frozen.training, f"'{name}' put a frozen submodule in train mode")
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    expect(
        any(g is not None and float(g.abs().sum()) > 0 for g in grads),
        f"'{name}' gave no gradient",
    )
    expect(
        all(g is None or bool(torch.isfinite(g).all()) for g in grads),
        f"'{name}' gave non-finite gradients",
    )
    json.dumps(defense.describe(), allow_nan=False)


@pytest.mark.parametrize("name", TRAINING)
def test_implements_objective_not_loss(name: str) -> None:
    """``Defense.loss`` is the template: a defense implements ``objective``."""
    cls = type(DEFENSES.create(name))
    expect(issubclass(cls, Defense), f"'{name}' is no robustseg.defenses.Defense")
    owners = [k.__qualname__ for k in cls.__mro__ if "loss" in vars(k) and k is not Defense]
    expect(not owners, f"'{name}' overrides Defense.loss in {owners}: implement objective")
    expect(
        "objective" in {m for k in cls.__mro__ if k is not Defense for m in vars(k)},
        f"'{name}' does not implement objective",
    )


def _keys(value: object) -> set[str]:
    if isinstance(value, dict):
        return set(value) | {k for v in value.values() for k in _keys(v)}
    return set()


@pytest.mark.parametrize("name", ALL)
def test_describe_names_every_argument_resolved(name: str) -> None:
    """The bench keys its cache on describe(): every argument, defaults included, and the
    training attack's own describe() must be in it."""
    defense = DEFENSES.create(name)
    described = defense.describe()
    arguments = inspect.signature(type(defense).__init__).parameters
    missing = [
        a
        for a in arguments
        if a != "self" and not a.endswith("_kwargs") and a not in _keys(described)
    ]
    expect(not missing, f"describe() of '{name}' lacks {missing}")
    if defense.attack is not None:
        expect(
            described["attack"] == defense.attack.describe(),
            f"describe()['attack'] of '{name}' is not its attack's describe()",
        )
    json.dumps(described, allow_nan=False)
