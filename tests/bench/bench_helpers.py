"""The tiny bench grid the bench tests start from (each test changes what it needs)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from robustseg.bench import BenchConfig, ComponentSpec


def tiny_config(out: Path, **changes: object) -> BenchConfig:
    base = BenchConfig(
        out=out,
        image_size=32,
        max_train_items=8,
        max_test_items=6,
        epochs=1,
        models=(ComponentSpec("segformer", {"variant": "tiny"}),),
        defenses=(
            ComponentSpec("none"),
            ComponentSpec("at", {"attack": {"name": "fgsm", "eps": 0.01}}),
        ),
        attacks=(ComponentSpec("pgd", {"steps": 2}), ComponentSpec("fgsm")),
        eps=(0.0, 0.02, 0.1),
        dataset_args={"num_items": 8},
        train={"batch_size": 4, "lr": 0.05},
        eval_batch_size=6,
    )
    return replace(base, **changes)  # type: ignore[arg-type]
