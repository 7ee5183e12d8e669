"""An ``onnx`` model entry in the bench, scored on onnxruntime (``score_with``)."""

from __future__ import annotations

from pathlib import Path

import pytest
from bench_helpers import tiny_config

from robustseg.bench import BenchConfig, ComponentSpec, run_bench
from robustseg.bench.grid import prepare
from robustseg.errors import ConfigError
from robustseg.models.onnx.entry import tiny_files

pytest.importorskip("onnx")


def _config(out: Path, path: str, **changes: object) -> BenchConfig:
    model = ComponentSpec("onnx", {"path": path, "score_with": "onnxruntime"})
    return tiny_config(
        out,
        **{
            "max_test_items": 4,
            "models": (model,),
            "defenses": (ComponentSpec("as-is"),),
            "attacks": (ComponentSpec("pgd", {"steps": 2}), ComponentSpec("fgsm")),
            "eps": (0.0, 0.05),
            "eval_batch_size": 4,
            **changes,
        },
    )  # type: ignore[arg-type]


def test_cells_carry_runtime_and_torch_scores(tmp_path: Path) -> None:
    path = tiny_files(tmp_path, 2)["path"]
    results = run_bench(_config(tmp_path / "out", path), progress=False)
    (training,) = results.trainings
    assert training.model_info is not None and len(training.model_info["sha256"]) == 64
    assert training.model_info["parity"]["argmax_agreement"] == 1.0
    cells = [c for c in results.cells if c.worst_of is None]  # the evaluated cells
    assert cells and all(c.scored_with == "onnxruntime" for c in cells)
    for cell in cells:
        assert cell.torch_scores is not None and cell.runtime_minus_torch is not None
        assert cell.runtime_minus_torch == pytest.approx(cell.miou - cell.torch_scores["miou"])
        assert abs(cell.runtime_minus_torch) < 0.05  # the same graph, two runtimes
    worst = [c for c in results.cells if c.worst_of is not None]
    assert worst and all(c.scored_with == "onnxruntime" for c in worst)


def test_score_with_and_the_file_key_the_cells(tmp_path: Path) -> None:
    path = tiny_files(tmp_path, 2)["path"]
    scored = prepare(_config(tmp_path / "a", path))
    plain = prepare(_config(tmp_path / "b", path, models=(ComponentSpec("onnx", {"path": path}),)))
    as_is = scored.config.defenses[0]
    scored_hash = scored.keys.train_hash(scored.config.models[0], as_is)
    assert scored_hash != plain.keys.train_hash(plain.config.models[0], as_is)
    other = tmp_path / "other"
    other.mkdir()
    changed = tiny_files(other, 3)["path"]  # another file at the same path: another key
    Path(path).write_bytes(Path(changed).read_bytes())
    again = prepare(_config(tmp_path / "c", path))
    assert again.keys.train_hash(again.config.models[0], as_is) != scored_hash


def test_trained_defense_with_score_with_is_refused(tmp_path: Path) -> None:
    path = tiny_files(tmp_path, 2)["path"]
    config = _config(tmp_path / "out", path, defenses=(ComponentSpec("none"),))
    with pytest.raises(ConfigError, match=r"'onnx'.*defense 'none' trains it") as info:
        prepare(config)
    assert info.value.hint is not None and 'defenses=["as-is"]' in info.value.hint
