"""The training loop: it learns, checkpoints, resumes exactly, refuses foreign run folders."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import nn

from robustseg import DATASETS, DEFENSES
from robustseg._provenance import stable_hash
from robustseg.engine import (
    TrainConfig,
    build_model,
    load_model,
    prepare_as_is,
    read_metadata,
    train,
)
from robustseg.engine._early_stopping import EarlyStopping
from robustseg.engine._fingerprint import weights_digest
from robustseg.engine._optimization import ClosedFormPolynomialLR
from robustseg.errors import CheckpointError, ConfigError, UnknownNameError
from robustseg.models import wrap_module
from robustseg.models._tinynet import TinyConvNet
from robustseg.models.safetensors_file import read_safetensors, write_safetensors

ATTACK = {"name": "pgd", "eps": 0.02, "steps": 1, "seed": 0}


def dataset(split: str = "train", num_items: int = 8, seed: int = 0) -> Any:
    return DATASETS.create(
        "synthetic-indoor", split=split, image_size=32, num_items=num_items, seed=seed
    )


def tiny_model(seed: int = 0) -> nn.Module:
    return build_model("segformer", variant="tiny", num_classes=2, seed=seed)


class Interrupting:
    """A dataset that raises KeyboardInterrupt in a given epoch (like Ctrl-C mid-epoch)."""

    def __init__(self, base: Any, epoch: int) -> None:
        self.base = base
        self.interrupt_epoch = epoch
        self.epoch = 0
        self.class_names = base.class_names
        self.num_classes = base.num_classes
        self.ignore_index = base.ignore_index
        self.free_class = base.free_class

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> Any:
        if self.epoch == self.interrupt_epoch:
            raise KeyboardInterrupt
        return self.base[index]

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        self.base.set_epoch(epoch)

    def describe(self) -> dict[str, Any]:
        return self.base.describe()


def config(**changes: Any) -> TrainConfig:
    base = {"epochs": 2, "batch_size": 4, "lr": 0.05, "seed": 0, "progress": False}
    return TrainConfig(**{**base, **changes})


def parameters(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def test_training_lowers_the_loss() -> None:
    data = dataset(num_items=8)
    result = train(
        tiny_model(),
        DEFENSES.create("none"),
        data,
        config=config(epochs=4, batch_size=4, lr=0.1),
    )
    losses = [record["train"]["total"] for record in result.history]
    assert len(losses) == 4 and result.epochs_completed == 4
    assert losses[-1] < 0.8 * losses[0], losses
    assert [r["epoch"] for r in result.history] == [1, 2, 3, 4]
    # The poly schedule decays the learning rate within the run.
    assert result.history[-1]["lr"] < result.history[0]["lr"] < 0.1


def test_outputs_checkpoints_and_metrics(tmp_path: Path) -> None:
    data, val = dataset(), dataset("val", num_items=4)
    result = train(
        tiny_model(),
        DEFENSES.create("mixed-at", attack=ATTACK),
        data,
        val_set=val,
        config=config(),
        out_dir=tmp_path,
    )
    names = {p.name for p in tmp_path.iterdir()}
    assert {
        "last.safetensors",
        "last.json",
        "last.state.safetensors",
        "best.safetensors",
        "best.json",
        "metrics.jsonl",
    } <= names
    assert not any(name.endswith(".tmp") for name in names)
    lines = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [line["epoch"] for line in lines] == [1, 2]
    assert {"ce_clean", "ce_adv", "total"} <= set(lines[0]["train"])
    assert 0.0 <= lines[0]["val_miou"] <= 1.0
    sidecar = json.loads((tmp_path / "last.json").read_text())
    del sidecar["content_sha256"], sidecar["record_sha256"]  # the digests (reliability.md)
    assert sidecar == read_metadata(tmp_path / "last.safetensors")
    assert sidecar["model"]["name"] == "segformer"
    assert sidecar["model"]["kwargs"] == {"variant": "tiny", "num_classes": 2}
    assert sidecar["defense"]["name"] == "mixed-at"
    assert sidecar["defense"]["attack"]["steps"] == 1
    assert sidecar["dataset"]["class"] == "SyntheticIndoor"
    assert sidecar["train_config"]["lr"] == 0.05
    assert sidecar["config_hash"] == result.config_hash
    assert sidecar["epoch"] == 2
    assert {"robustseg", "torch", "transformers", "segmentation-models-pytorch"} <= set(
        sidecar["versions"]
    )
    best = read_metadata(tmp_path / "best.safetensors")
    assert best["epoch"] == result.best_epoch
    assert best["best_metric"] == pytest.approx(result.best_metric)
    assert result.best_checkpoint == tmp_path / "best.safetensors"
    # The last checkpoint reloads to the trained model's predictions.
    again, _ = load_model(tmp_path / "last.safetensors")
    x = torch.stack([val[i][0] for i in range(2)])
    result.model.eval()
    with torch.no_grad():
        assert torch.equal(result.model(x), again(x))


def test_resume_after_interrupt_equals_uninterrupted_run(tmp_path: Path) -> None:
    defense = {"name": "mixed-at", "attack": ATTACK}

    def run(data: Any, out: Path | None) -> Any:
        spec = dict(defense)
        return train(
            tiny_model(),
            DEFENSES.create(spec.pop("name"), **spec),
            data,
            config=config(epochs=2),
            out_dir=out,
        )

    reference = run(dataset(), None)
    with pytest.raises(KeyboardInterrupt):
        run(Interrupting(dataset(), epoch=1), tmp_path)
    # Epoch 1 was completed and kept; epoch 2 never finished.
    assert read_metadata(tmp_path / "last.safetensors")["epoch"] == 1
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 1
    resumed = run(dataset(), tmp_path)
    assert resumed.resumed_from == 1
    assert resumed.epochs_run == 1
    assert [r["epoch"] for r in resumed.history] == [1, 2]
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 2
    expected, got = parameters(reference.model), parameters(resumed.model)
    assert expected.keys() == got.keys()
    for key in expected:
        assert torch.allclose(expected[key].float(), got[key].float(), atol=1e-6), key
    # A finished run in the same folder is not trained again.
    again = run(dataset(), tmp_path)
    assert again.epochs_run == 0 and again.epochs_completed == 2


def test_other_config_in_the_folder_is_refused(tmp_path: Path) -> None:
    data = dataset(num_items=4)
    train(tiny_model(), DEFENSES.create("none"), data, config=config(epochs=1), out_dir=tmp_path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(CheckpointError, match="lr") as info:
        train(
            tiny_model(),
            DEFENSES.create("none"),
            data,
            config=config(epochs=1, lr=0.02),
            out_dir=tmp_path,
        )
    assert "another configuration" in str(info.value)
    with pytest.raises(CheckpointError, match="defense"):
        train(
            tiny_model(),
            DEFENSES.create("at", attack=ATTACK),
            data,
            config=config(epochs=1),
            out_dir=tmp_path,
        )
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert after == before
    # Device, workers and logging do not change the result: resuming with them is fine.
    same = train(
        tiny_model(),
        DEFENSES.create("none"),
        data,
        config=config(epochs=1, device="cpu", log_every=3),
        out_dir=tmp_path,
    )
    assert same.epochs_run == 0


def test_corrupt_checkpoint_in_the_folder(tmp_path: Path) -> None:
    data = dataset(num_items=4)
    train(tiny_model(), DEFENSES.create("none"), data, config=config(epochs=1), out_dir=tmp_path)
    last = tmp_path / "last.safetensors"
    last.write_bytes(last.read_bytes()[:200])
    with pytest.raises(CheckpointError, match=r"last\.safetensors"):
        train(tiny_model(), DEFENSES.create("none"), data, config=config(), out_dir=tmp_path)


def test_early_stopping(tmp_path: Path) -> None:
    data, val = dataset(num_items=4), dataset("val", num_items=2)
    # A vanishing learning rate: the validation mIoU cannot improve after epoch 1.
    result = train(
        tiny_model(),
        DEFENSES.create("none"),
        data,
        val_set=val,
        config=config(epochs=5, lr=1e-12, patience=2),
        out_dir=tmp_path,
    )
    assert result.stopped_early
    assert result.epochs_completed == 3
    assert result.best_epoch == 1
    assert read_metadata(tmp_path / "best.safetensors")["epoch"] == 1
    rerun = train(
        tiny_model(),
        DEFENSES.create("none"),
        data,
        val_set=val,
        config=config(epochs=5, lr=1e-12, patience=2),
        out_dir=tmp_path,
    )
    assert rerun.epochs_run == 0 and rerun.stopped_early


def test_steps_per_epoch_and_seeds() -> None:
    data = dataset(num_items=8)

    def run(seed: int) -> Any:
        return train(
            tiny_model(),
            DEFENSES.create("none"),
            data,
            config=config(epochs=1, batch_size=2, steps_per_epoch=2, seed=seed),
        )

    first, second, other = run(0), run(0), run(1)
    assert first.history[0]["steps"] == 2
    assert first.history[0]["train"] == second.history[0]["train"]
    assert first.history[0]["train"] != other.history[0]["train"]


def test_bad_inputs() -> None:
    data = dataset(num_items=4)
    with pytest.raises(ConfigError, match="num_classes"):
        train(
            build_model("segformer", variant="tiny", num_classes=3),
            DEFENSES.create("none"),
            data,
            config=config(),
        )
    with pytest.raises(ConfigError, match=r"encoder\.stage9"):
        train(
            tiny_model(),
            DEFENSES.create("hidden-at", layers="encoder.stage9"),
            data,
            config=config(),
        )
    with pytest.raises(ConfigError, match="`epochs`"):
        TrainConfig(epochs=0)
    with pytest.raises(ConfigError, match="`lr`"):
        TrainConfig(lr=-1.0)
    with pytest.raises(ConfigError, match="`device`"):
        train(tiny_model(), DEFENSES.create("none"), data, config=config(device="tpu:x"))


def test_amp_channels_last_and_workers() -> None:
    data = dataset(num_items=4)
    plain = train(
        tiny_model(), DEFENSES.create("none"), data, config=config(epochs=1, batch_size=2)
    )
    # Workers load the same items (the data is deterministic per index): same result.
    workers = train(
        tiny_model(),
        DEFENSES.create("none"),
        data,
        config=config(epochs=1, batch_size=2, num_workers=1),
    )
    assert workers.history[0]["train"] == plain.history[0]["train"]
    # Mixed precision (bfloat16 on CPU) and channels-last train with a finite loss.
    fast = train(
        tiny_model(),
        DEFENSES.create("hidden-at", attack=ATTACK),
        data,
        config=config(epochs=1, batch_size=2, amp=True, channels_last=True),
    )
    assert all(math.isfinite(v) for v in fast.history[0]["train"].values())


@pytest.mark.parametrize("name", [n for n in DEFENSES.list() if DEFENSES.create(n).trains])
def test_every_defense_trains_and_reloads(name: str, tmp_path: Path) -> None:
    data = dataset(num_items=4)
    result = train(
        tiny_model(),
        DEFENSES.create(name),
        data,
        config=config(epochs=1, batch_size=2, steps_per_epoch=2),
        out_dir=tmp_path,
    )
    assert result.history[0]["steps"] == 2
    assert math.isfinite(result.history[0]["train"]["total"])
    again, meta = load_model(tmp_path / "best.safetensors")
    assert meta["defense"]["name"] == name
    x = torch.stack([data[i][0] for i in range(2)])
    result.model.eval()
    with torch.no_grad():
        assert torch.equal(result.model(x), again(x))


def poly(step: int, total: int, lr: float = 0.05, power: float = 0.9) -> float:
    """The poly learning rate of optimiser step ``step`` (0-based) of ``total``."""
    return lr * (1.0 - step / total) ** power


def test_poly_schedule_is_the_formula_at_every_step() -> None:
    param = nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.SGD([param], lr=0.05, momentum=0.9)
    scheduler = ClosedFormPolynomialLR(optimizer, total_iters=1000, power=0.9)
    assert isinstance(scheduler, torch.optim.lr_scheduler.PolynomialLR)
    for step in range(1000):
        # Exactly the formula (torch's recursive update drifts from it by rounding).
        assert optimizer.param_groups[0]["lr"] == poly(step, 1000), step
        optimizer.step()
        scheduler.step()
    assert optimizer.param_groups[0]["lr"] == 0.0
    # Restored from its state_dict, a fresh schedule continues where the old one was.
    again = torch.optim.SGD([param], lr=0.05, momentum=0.9)
    other = ClosedFormPolynomialLR(again, total_iters=1000, power=0.9)
    saved = ClosedFormPolynomialLR(optimizer, total_iters=1000, power=0.9)
    for _ in range(10):
        optimizer.step()
        saved.step()
    other.load_state_dict(json.loads(json.dumps(saved.state_dict())))  # it is stored as JSON
    other.step()
    saved.step()
    assert again.param_groups[0]["lr"] == optimizer.param_groups[0]["lr"] == poly(11, 1000)


def test_learning_rate_of_every_epoch_follows_the_poly_formula(tmp_path: Path) -> None:
    data = dataset(num_items=8)
    result = train(
        tiny_model(),
        DEFENSES.create("none"),
        data,
        config=config(epochs=3, batch_size=2, steps_per_epoch=2),
        out_dir=tmp_path,
    )
    # Each record holds the rate of the epoch's last step: steps 1, 3, 5 of 6.
    assert [r["lr"] for r in result.history] == [poly(1, 6), poly(3, 6), poly(5, 6)]
    _, state = read_safetensors(tmp_path / "last.state.safetensors")
    assert state["scheduler"]["last_epoch"] == 6
    assert state["scheduler"]["total_iters"] == 6


def test_resumed_run_continues_the_schedule(tmp_path: Path) -> None:
    def run(data: Any, out: Path | None, epochs: int = 3) -> Any:
        return train(
            tiny_model(),
            DEFENSES.create("none"),
            data,
            config=config(epochs=epochs, batch_size=2, steps_per_epoch=2),
            out_dir=out,
        )

    reference = run(dataset(), None)
    with pytest.raises(KeyboardInterrupt):
        run(Interrupting(dataset(), epoch=2), tmp_path)
    resumed = run(dataset(), tmp_path)
    assert resumed.resumed_from == 2
    assert [r["lr"] for r in resumed.history] == [r["lr"] for r in reference.history]
    assert [r["train"] for r in resumed.history] == [r["train"] for r in reference.history]
    for key, value in parameters(reference.model).items():
        assert torch.equal(value, parameters(resumed.model)[key]), key


def test_resume_hash_is_the_library_hash_of_what_the_checkpoint_records(tmp_path: Path) -> None:
    data = dataset(num_items=4)
    cfg = config(epochs=1)
    result = train(tiny_model(), DEFENSES.create("none"), data, config=cfg, out_dir=tmp_path)
    meta = read_metadata(tmp_path / "last.safetensors")
    recorded = {
        key: meta[key]
        for key in ("training_format", "model", "defense", "dataset", "val_dataset", "init")
    }
    recorded["train_config"] = cfg.hashed()
    assert result.config_hash == meta["config_hash"] == stable_hash(recorded)


def test_folder_of_another_training_format_is_refused(tmp_path: Path) -> None:
    data = dataset(num_items=4)
    train(tiny_model(), DEFENSES.create("none"), data, config=config(), out_dir=tmp_path)
    # A folder written before the format existed (other seeds, no schedule state).
    last = tmp_path / "last.safetensors"
    tensors, meta = read_safetensors(last)
    del meta["training_format"]
    meta["config_hash"] = "0123456789abcdef"
    write_safetensors(last, tensors, meta)
    with pytest.raises(CheckpointError, match=r"training_format: None -> \d"):
        train(tiny_model(), DEFENSES.create("none"), data, config=config(), out_dir=tmp_path)


def test_training_state_without_schedule_is_refused_as_corrupt(tmp_path: Path) -> None:
    with pytest.raises(KeyboardInterrupt):
        train(
            tiny_model(),
            DEFENSES.create("none"),
            Interrupting(dataset(num_items=4), epoch=1),
            config=config(),
            out_dir=tmp_path,
        )
    path = tmp_path / "last.state.safetensors"
    tensors, state = read_safetensors(path)
    del state["scheduler"]
    write_safetensors(path, tensors, state)
    with pytest.raises(CheckpointError, match=r"last\.state\.safetensors' is corrupt"):
        train(
            tiny_model(),
            DEFENSES.create("none"),
            dataset(num_items=4),
            config=config(),
            out_dir=tmp_path,
        )


@pytest.mark.parametrize(
    ("metrics", "best", "stopped"),
    [
        ([0.5, 0.4, 0.3], [True, False, False], True),  # patience 2: stop after epoch 3
        ([math.nan, 0.1, 0.1], [True, True, False], False),  # NaN first epoch is still best
        ([0.5, 0.55, 0.5], [True, False, False], True),  # +0.05 is not > min_delta 0.1
        ([None, None, None], [True, True, True], False),  # no validation set: never stops
    ],
)
def test_early_stopping_rules(metrics: list[Any], best: list[bool], stopped: bool) -> None:
    stopping = EarlyStopping(patience=2, min_delta=0.1)
    assert [stopping.update(e + 1, m) for e, m in enumerate(metrics)] == best
    assert stopping.stopped_early is stopped
    again = EarlyStopping(patience=2, min_delta=0.1)
    again.restore(json.loads(json.dumps(stopping.state())))
    assert again == stopping


# --------------------------------------------------------------------------- fine-tuning
FROZEN = ("encoder.stage1", "encoder.stage2")
FROZEN_PATHS = ("net.segformer.stages.0.", "net.segformer.stages.1.")


def test_frozen_parts_stay_bit_identical_while_the_rest_trains(tmp_path: Path) -> None:
    model = tiny_model()
    before = parameters(model)
    result = train(
        model,
        DEFENSES.create("none"),
        dataset(num_items=4),
        config=config(epochs=1, batch_size=2, lr=0.1, freeze=FROZEN),
        out_dir=tmp_path,
    )
    after = parameters(result.model)
    frozen = [k for k in before if k.startswith(FROZEN_PATHS)]
    trained = [
        k for k in before if not k.startswith(FROZEN_PATHS) and before[k].is_floating_point()
    ]
    assert frozen and trained
    assert all(torch.equal(before[k], after[k]) for k in frozen)
    changed = [k for k in trained if not torch.equal(before[k], after[k])]
    assert len(changed) > 0.5 * len(trained), changed
    # requires_grad is given back after the run; the record names the parts.
    assert all(p.requires_grad for p in result.model.parameters())
    meta = read_metadata(tmp_path / "last.safetensors")
    assert meta["frozen"]["parts"] == {
        "encoder.stage1": "net.segformer.stages.0",
        "encoder.stage2": "net.segformer.stages.1",
    }
    assert meta["frozen"]["parameters"] == len([k for k in frozen if "running" not in k])
    assert meta["train_config"]["freeze"] == list(FROZEN)


def test_frozen_batchnorm_keeps_its_running_statistics() -> None:
    torch.manual_seed(0)
    model = wrap_module(TinyConvNet(2), num_classes=2, layer_aliases=TinyConvNet.ALIASES)
    before = parameters(model)
    result = train(
        model,
        DEFENSES.create("at", attack=ATTACK),
        dataset(num_items=4),
        config=config(epochs=1, batch_size=2, freeze=["net.stage1"]),
    )
    after = parameters(result.model)
    stage1 = [k for k in before if k.startswith("net.stage1.")]
    assert any("running_mean" in k for k in stage1)
    assert all(torch.equal(before[k], after[k]) for k in stage1), stage1
    # An unfrozen BatchNorm did learn its statistics.
    assert not torch.equal(before["net.stage2.1.running_mean"], after["net.stage2.1.running_mean"])


def test_unknown_or_ambiguous_parts_to_freeze_are_refused(tmp_path: Path) -> None:
    data = dataset(num_items=4)
    with pytest.raises(
        UnknownNameError, match=r"'encoder\.stag1'\. Did you mean 'encoder\.stage1'"
    ):
        train(
            tiny_model(),
            DEFENSES.create("none"),
            data,
            config=config(freeze=["encoder.stag1"]),
            out_dir=tmp_path,
        )
    assert not any(tmp_path.iterdir())
    # An smp encoder's stages are outputs of one module: module paths are asked for.
    deeplab = build_model("deeplabv3", num_classes=2, seed=0)
    with pytest.raises(ConfigError, match=r"taps 'net\.encoder'") as info:
        train(deeplab, DEFENSES.create("none"), data, config=config(freeze=["encoder.stage2"]))
    assert "net.encoder.layer1" in (info.value.hint or "")
    with pytest.raises(ConfigError, match="all of them are frozen"):
        train(tiny_model(), DEFENSES.create("none"), data, config=config(freeze=["net"]))


def test_globs_and_module_paths_freeze_the_same_parameters() -> None:
    from robustseg.engine._freezing import resolve_frozen

    model = tiny_model()
    by_glob = resolve_frozen(model, ["encoder.stage[12]"])
    assert list(by_glob) == list(FROZEN)
    assert resolve_frozen(model, ["net.segformer.stages.0"]) == {
        "net.segformer.stages.0": by_glob["encoder.stage1"]
    }


def test_adamw_takes_effect() -> None:
    """AdamW's first step moves every weight with a gradient by about lr (SGD does not)."""

    def one_step(optimizer: str) -> list[torch.Tensor]:
        model = tiny_model()
        before = parameters(model)
        cfg = config(
            epochs=1,
            batch_size=2,
            steps_per_epoch=1,
            lr=1e-3,
            weight_decay=0.0,
            optimizer=optimizer,
            schedule="constant",
        )
        after = parameters(
            train(model, DEFENSES.create("none"), dataset(num_items=4), config=cfg).model
        )
        return [
            (after[k] - before[k]).flatten()
            for k in before
            if before[k].is_floating_point() and "running" not in k
        ]

    # Adam's first step is lr * g / (|g| + eps): about lr unless the gradient is tiny,
    # never more. SGD's first step is lr * g.
    adamw = torch.cat(one_step("adamw")).abs()
    moved = adamw[adamw > 0]
    assert float(moved.max()) <= 1e-3 * 1.0001
    assert float(moved.median()) == pytest.approx(1e-3, rel=0.01)
    sgd = torch.cat(one_step("sgd")).abs()
    assert float(sgd[sgd > 0].median()) < 1e-4


@pytest.mark.parametrize(
    ("schedule", "expected"),
    [
        ("cosine", [0.05 * (1 + math.cos(math.pi * t / 4)) / 2 for t in range(4)]),
        ("constant", [0.05] * 4),
    ],
)
def test_schedules(schedule: str, expected: list[float]) -> None:
    cfg = config(epochs=4, batch_size=2, steps_per_epoch=1, schedule=schedule)
    result = train(tiny_model(), DEFENSES.create("none"), dataset(num_items=2), config=cfg)
    assert [r["lr"] for r in result.history] == pytest.approx(expected, rel=1e-12)


def test_fine_tuning_records_its_start_and_resumes_exactly(tmp_path: Path) -> None:
    cfg = config(
        epochs=2,
        batch_size=2,
        steps_per_epoch=2,
        optimizer="adamw",
        schedule="cosine",
        freeze=["encoder.stage1"],
    )

    def run(data: Any, out: Path | None, seed: int = 0) -> Any:
        return train(tiny_model(seed), DEFENSES.create("none"), data, config=cfg, out_dir=out)

    reference = run(dataset(), None)
    with pytest.raises(KeyboardInterrupt):
        run(Interrupting(dataset(), epoch=1), tmp_path)
    meta = read_metadata(tmp_path / "last.safetensors")
    assert meta["init"] == {
        "model": {"name": "segformer", "kwargs": {"variant": "tiny", "num_classes": 2}},
        "weights_sha256": weights_digest(tiny_model()),
    }
    assert weights_digest(tiny_model(1)) != meta["init"]["weights_sha256"]
    # Other starting weights are another run: the folder is not continued from them.
    with pytest.raises(CheckpointError, match=r"init\.weights_sha256"):
        run(dataset(), tmp_path, seed=1)
    resumed = run(dataset(), tmp_path)
    assert resumed.resumed_from == 1
    assert [r["lr"] for r in resumed.history] == [r["lr"] for r in reference.history]
    for key, value in parameters(reference.model).items():
        assert torch.equal(value, parameters(resumed.model)[key]), key


# --------------------------------------------------------------------------- as-is
def test_as_is_is_not_trained_but_saved_once(tmp_path: Path) -> None:
    model = tiny_model()
    with pytest.raises(ConfigError, match="'as-is' does not"):
        train(model, DEFENSES.create("as-is"), dataset(num_items=4), out_dir=tmp_path / "run")
    assert not (tmp_path / "run").exists()
    result = prepare_as_is(model, tmp_path / "run", metadata={"note": "deployed"})
    assert result.epochs_completed == 0 and result.history == []
    assert result.best_checkpoint == tmp_path / "run" / "best.safetensors"
    again, meta = load_model(result.best_checkpoint)
    assert meta["defense"] == {"name": "as-is", "attack": None}
    assert meta["note"] == "deployed"
    assert meta["init"]["weights_sha256"] == weights_digest(model) == weights_digest(again)
    x = torch.rand(2, 3, 32, 32)
    model.eval()
    with torch.no_grad():
        assert torch.equal(model(x), again(x))
