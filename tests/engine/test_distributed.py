"""torch.distributed on CPU (gloo, 2 processes): sharded evaluation and DDP training are exact.

Each multi-process test spawns two ranks with ``torch.multiprocessing`` (the torchrun
environment variables set by hand, a free port) and compares their results with the same
work done in this single process.
"""

from __future__ import annotations

import os
import socket
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
import torch.multiprocessing as mp
from batch_rounding import assert_confusions_match, assert_predictions_match
from torch import nn
from torch.utils.data import Dataset

from robustseg import ATTACKS, DEFENSES
from robustseg.engine import TrainConfig, distributed, evaluate, loaders, resolve_device, train
from robustseg.engine import device as device_module
from robustseg.engine.loaders import make_loader
from robustseg.errors import ConfigError
from robustseg.models import wrap_module

WORLD = 2


# ---------------------------------------------------------------------------- helpers
class Squares(Dataset[tuple[torch.Tensor, torch.Tensor]]):
    """Seeded random images; the label is whether the red channel exceeds 0.5 (no ignored
    pixels, so per-rank mean losses average to the global mean exactly)."""

    num_classes = 2
    class_names = ("low", "high")
    ignore_index = 255
    free_class = None

    def __init__(self, n: int, size: int = 32, seed: int = 0) -> None:
        generator = torch.Generator().manual_seed(seed)
        self.images = torch.rand(n, 3, size, size, generator=generator)
        self.masks = (self.images[:, 0] > 0.5).long()

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.images[index], self.masks[index]

    def describe(self) -> dict[str, Any]:
        return {"class": "Squares", "num_items": len(self)}


def plain_model() -> nn.Module:
    """A BatchNorm-free network (with BatchNorm, per-rank batch statistics differ)."""
    torch.manual_seed(0)
    net = nn.Sequential(
        nn.Conv2d(3, 6, 3, padding=1), nn.ReLU(), nn.Conv2d(6, 6, 3, padding=1), nn.ReLU()
    )
    net.append(nn.Conv2d(6, 2, 1))
    return wrap_module(net, 2)


def bn_model() -> nn.Module:
    """A seeded conv + BatchNorm net (eval mode in evaluation) whose high-class logit
    follows the red channel, so that predictions vary per pixel and PGD flips some."""
    torch.manual_seed(0)
    conv = nn.Conv2d(3, 2, 3, padding=1)
    with torch.no_grad():
        conv.weight.mul_(0.3)
        conv.weight[1, 0, 1, 1] += 10.0
        conv.bias.copy_(torch.tensor([0.0, -5.0]))
    return wrap_module(nn.Sequential(conv, nn.BatchNorm2d(2)), 2, mean=(0, 0, 0), std=(1, 1, 1))


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _entry(rank: int, port: int, fn: Callable[..., Any], args: tuple[Any, ...], out: str) -> None:
    os.environ.update(
        RANK=str(rank),
        LOCAL_RANK=str(rank),
        WORLD_SIZE=str(WORLD),
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
    )
    torch.set_num_threads(1)
    assert distributed.init()
    try:
        torch.save(fn(rank, *args), Path(out) / f"{rank}.pt")
    finally:
        distributed.destroy()


def run_ranks(fn: Callable[..., Any], *args: Any) -> list[Any]:
    """Run ``fn(rank, *args)`` on 2 gloo ranks; their return values, by rank."""
    with tempfile.TemporaryDirectory() as out:
        mp.start_processes(
            _entry,
            args=(free_port(), fn, args, out),
            nprocs=WORLD,
            join=True,
            start_method="spawn",
        )
        return [torch.load(Path(out) / f"{r}.pt", weights_only=False) for r in range(WORLD)]


# ---------------------------------------------------------------------------- no processes
def test_single_process_helpers_without_group() -> None:
    assert not distributed.is_distributed()
    assert (distributed.rank(), distributed.world_size(), distributed.is_main()) == (0, 1, True)
    assert distributed.broadcast_object({"a": 1}) == {"a": 1}
    assert distributed.run_on_main(lambda: 3) == 3
    assert distributed.all_reduce_mean({"x": 2.0}) == {"x": 2.0}
    distributed.barrier()


def test_one_resolve_device() -> None:
    assert device_module.resolve_device is resolve_device
    assert resolve_device("cpu") == resolve_device(torch.device("cpu")) == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    # Without a group a device is kept as it is (LOCAL_RANK only counts under torchrun).
    assert resolve_device(torch.device("cuda")) == torch.device("cuda")
    with pytest.raises(ConfigError, match=r"`device`.*'tpu:x'"):
        resolve_device("tpu:x")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA is not available"):
            resolve_device("cuda:0")


def test_shard_batches_cover_the_batches_in_order() -> None:
    for n, batch, world in [(7, 2, 2), (7, 3, 2), (1, 4, 2), (10, 1, 3), (5, 2, 4)]:
        shards = [loaders.shard_batches(n, batch, rank=r, world=world) for r in range(world)]
        flat = [b for shard in shards for b in shard]
        assert flat == [list(range(s, min(s + batch, n))) for s in range(0, n, batch)]
        sizes = [len(s) for s in shards]
        assert max(sizes) - min(sizes) <= 1


def test_sharded_sampler_slices_the_single_process_batches() -> None:
    data = Squares(10, size=4)
    loader = make_loader(
        data,
        batch_size=4,
        shuffle=True,
        seed=123,
        num_workers=0,
        drop_last=True,
        pin_memory=False,
    )
    single = [index.tolist() for _, _, index in loader]
    ranks = [list(loaders.ShardedBatchSampler(10, 4, seed=123, rank=r, world=2)) for r in range(2)]
    assert [a + b for a, b in zip(*ranks, strict=True)] == single
    with pytest.raises(ConfigError, match=r"batch size \(5\).*processes \(2\)"):
        loaders.ShardedBatchSampler(10, 5, seed=0, rank=0, world=2)


def test_init_names_missing_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    monkeypatch.delenv("MASTER_ADDR", raising=False)
    with pytest.raises(ConfigError, match="MASTER_ADDR"):
        distributed.init()
    monkeypatch.setenv("WORLD_SIZE", "two")
    with pytest.raises(ConfigError, match="'two'"):
        distributed.init()
    monkeypatch.delenv("WORLD_SIZE")
    assert distributed.init() is False


# ---------------------------------------------------------------------------- evaluation
def _attack() -> Any:
    return ATTACKS.create("pgd", eps=0.03, steps=2, seed=7)


def _sharded_eval(rank: int) -> dict[str, Any]:
    model = bn_model()
    data = Squares(7)
    clean = evaluate(model, data, batch_size=2, keep_predictions=True)
    attacked = evaluate(model, data, attack=_attack(), batch_size=2)
    return {
        "clean": clean.per_image_confusion,
        "clean_total": clean.confusion,
        "predictions": clean.predictions,
        "attacked": attacked.per_image_confusion,
        "attacked_miou": attacked.miou,
        "n": attacked.n_images,
        # In a group a CUDA device without index is this rank's GPU (no GPU needed to say so).
        "devices": [resolve_device(torch.device("cuda")), resolve_device("cpu")],
    }


@pytest.mark.slow  # separate processes: seconds each (daily runs stay short)
def test_sharded_evaluation_is_exact_clean_and_under_pgd() -> None:
    ranks = run_ranks(_sharded_eval)
    model, data = bn_model(), Squares(7)
    clean = evaluate(model, data, batch_size=2, keep_predictions=True)
    attacked = evaluate(model, data, attack=_attack(), batch_size=2)
    assert not torch.equal(clean.per_image_confusion, attacked.per_image_confusion)
    for rank, result in enumerate(ranks):  # every rank holds the full, dataset-ordered result
        assert result["devices"] == [torch.device("cuda", rank), torch.device("cpu")]
        assert result["n"] == 7
        # Other shards are other batches: per image equal up to rounding (batch_rounding),
        # and the all-reduced totals exactly the sum of the gathered per-image matrices.
        assert_confusions_match(result["clean"], clean.per_image_confusion)
        assert torch.equal(result["clean_total"], result["clean"].sum(0))
        assert_predictions_match(result["predictions"], clean.predictions)
        assert_confusions_match(result["attacked"], attacked.per_image_confusion)
        assert result["attacked_miou"] == pytest.approx(attacked.miou, abs=0.01)


# ---------------------------------------------------------------------------- training
class InterruptAfter:
    """A defense that raises KeyboardInterrupt on its ``limit + 1``-th loss (Ctrl-C)."""

    def __init__(self, inner: Any, limit: int) -> None:
        self.inner = inner
        self.limit = limit
        self.calls = 0

    def loss(self, *args: Any, **kwargs: Any) -> Any:
        self.calls += 1
        if self.calls > self.limit:
            raise KeyboardInterrupt
        return self.inner.loss(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


DEFENSE_SPECS: dict[str, dict[str, Any]] = {
    "none": {},
    "at": {"attack": {"name": "pgd", "eps": 0.03, "steps": 1, "seed": 3}},
}
TRAIN = TrainConfig(epochs=2, batch_size=4, lr=0.1, patience=None, device="cpu", progress=False)


def _ddp_train(rank: int, out: str) -> dict[str, Any]:
    results: dict[str, Any] = {}
    for name, kwargs in DEFENSE_SPECS.items():
        folder = Path(out) / name
        model = plain_model()
        # Interrupted in epoch 2 (2 steps per epoch), then resumed from epoch 1's checkpoint.
        with pytest.raises(KeyboardInterrupt):
            train(
                model,
                InterruptAfter(DEFENSES.create(name, **kwargs), 2),
                Squares(8),
                config=TRAIN,
                out_dir=folder,
            )
        resumed = train(
            plain_model(), DEFENSES.create(name, **kwargs), Squares(8), config=TRAIN, out_dir=folder
        )
        results[name] = {
            "state": {k: v.clone() for k, v in resumed.model.state_dict().items()},
            "resumed_from": resumed.resumed_from,
            "history": resumed.history,
        }
    return results


@pytest.mark.slow  # separate processes: seconds each (daily runs stay short)
def test_ddp_training_equals_one_process_on_the_whole_batch(tmp_path: Path) -> None:
    ranks = run_ranks(_ddp_train, str(tmp_path))
    for name, kwargs in DEFENSE_SPECS.items():
        single = train(plain_model(), DEFENSES.create(name, **kwargs), Squares(8), config=TRAIN)
        expected = single.model.state_dict()
        initial = dict(plain_model().named_parameters())
        for result in ranks:
            assert result[name]["resumed_from"] == 1, name
            for key, value in expected.items():
                if key in initial:  # every parameter learned (a buffer need not)
                    assert not torch.allclose(initial[key], value), (name, key)
                torch.testing.assert_close(result[name]["state"][key], value, atol=1e-5, rtol=1e-4)
        # The logged loss is the mean over the ranks: the single-process mean.
        for got, want in zip(ranks[0][name]["history"], single.history, strict=True):
            assert got["train"]["total"] == pytest.approx(want["train"]["total"], rel=1e-4)
            assert got["lr"] == want["lr"]  # the resumed schedule continued exactly
        # Rank 0 alone wrote the run: one metrics line per epoch, checkpoints present.
        folder = tmp_path / name
        lines = (folder / "metrics.jsonl").read_text().splitlines()
        assert len(lines) == 2
        assert (folder / "last.safetensors").is_file() and (folder / "best.safetensors").is_file()
