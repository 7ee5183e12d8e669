"""A cached training whose checkpoint was deleted is trained again (its done.json stayed, so
it was never redone and every later run failed on the missing file)."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
from bench_helpers import tiny_config

from robustseg.bench import ComponentSpec, run_bench


@pytest.mark.parametrize("lost", ["best.safetensors", "best.json"])
def test_a_deleted_checkpoint_is_trained_again(
    tmp_path: Path, lost: str, caplog: pytest.LogCaptureFixture
) -> None:
    config = tiny_config(
        tmp_path / "out",
        defenses=(ComponentSpec("none"),),
        attacks=(ComponentSpec("fgsm"),),
        eps=(0.0, 0.02),
    )
    first = run_bench(config, progress=False)
    (train_dir,) = (config.out / "cache" / "train").iterdir()
    (train_dir / lost).unlink()
    (cell,) = [c for c in first.cells if c.eps == 0.02]
    (config.out / "cache" / "cells" / f"{cell.cell_hash}.json").unlink()  # needs the model
    with caplog.at_level(logging.WARNING):
        again = run_bench(config, progress=False)
    assert f"{lost} is missing, so it is trained again" in caplog.text
    assert (train_dir / "best.safetensors").is_file() and (train_dir / "best.json").is_file()
    assert again.missing == []
    (redone,) = [c for c in again.cells if c.eps == 0.02]
    assert redone.miou == pytest.approx(cell.miou, abs=1e-9)
